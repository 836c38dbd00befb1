"""Concurrency pools: what may not share a machine's cores with its own kind.

Every heavy asset names one of these pools (``@asset(pool=...)``); the instance's ``dagster.yaml`` sets the
limits. The shipped ``resources/dagster.yaml`` (copied into $DAGSTER_HOME by `make run` / `make dev` when
it has none) sets each to 1: on the 2-core machine two trainings side by side each ran 2-4x slower than alone.
Simulation is the exception measured so far: two rendering processes run at full speed each
(docs/BENCHMARKS.md), so with ``data_workers = 2`` (the cpu profile's) ``sweet_simulation`` needs 2: `make run`
and friends set that when they create the instance. On a larger machine or
a cluster raise a pool's limit with ``dagster instance concurrency set <pool> <n>``."""

TRAINING_POOL = "sweet_training"  # planner base / LoRA, video baseline, predictors
# robosuite rollouts with offscreen rendering (episodes, closed loop), and the data stage's task-state probe,
# which a data worker trains on one thread: about one core a step
SIMULATION_POOL = "sweet_simulation"
INFERENCE_POOL = "sweet_inference"  # planner and video-baseline sampling over every held-out transition

POOLS = (TRAINING_POOL, SIMULATION_POOL, INFERENCE_POOL)
