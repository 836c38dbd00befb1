"""Two pooled assets on the project's dask executor (a local cluster of two worker processes), for
tests/test_operations.py: a code location a launched run can reconstruct in another process."""

import os
import time

from dagster import Definitions, MaterializeResult, asset, define_asset_job

from resources.executors import executor_for
from resources.pools import SIMULATION_POOL, TRAINING_POOL


@asset(pool=TRAINING_POOL)
def trains() -> MaterializeResult:
    time.sleep(1)
    return MaterializeResult(metadata={"pid": os.getpid()})


@asset(pool=SIMULATION_POOL)
def simulates() -> MaterializeResult:
    time.sleep(1)
    return MaterializeResult(metadata={"pid": os.getpid()})


defs = Definitions(assets=[trains, simulates], jobs=[define_asset_job("pooled", selection=[trains, simulates])],
                   executor=executor_for({"kind": "dask", "cluster": {"local": {
                       "n_workers": 2, "threads_per_worker": 1, "dashboard_address": ":0"}}}))
