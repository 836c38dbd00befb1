# The Dagster instance configuration sweet-pipeline ships (copied into $DAGSTER_HOME by `make run`,
# `make dev` and `make rebuild-stale` when that folder has no dagster.yaml of its own).
# One heavy step per pool at a time (resources/pools.py): sweet_training, sweet_simulation,
# sweet_inference. Raise a pool on a bigger machine: `dagster instance concurrency set sweet_training 4`.
concurrency:
  pools:
    default_limit: 1
  runs:
    max_concurrent_runs: 4
telemetry:
  enabled: false
