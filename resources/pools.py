"""Concurrency pools: what may not share a machine's cores with its own kind.

Every heavy asset names one of these pools (``@asset(pool=...)``); the instance's ``dagster.yaml`` sets the
limits. The shipped ``resources/dagster.yaml`` (copied into $DAGSTER_HOME by `make run` / `make dev` when
it has none) sets each to 1: on the 2-core machine two trainings side by side each ran 2-4x slower than alone.
Simulation is the exception measured so far: two rendering processes run at full speed each
(docs/BENCHMARKS.md), so ``sweet_simulation`` admits the profile's ``data_workers`` (2 in the cpu profiles): `make run`
and friends set that when they create the instance. Likewise ``sweet_training`` admits ``train_workers``: two
predictor trainings at one torch thread each do ~1.4x the work of one at two (`make run` gives each process
``torch_threads // train_workers`` threads; a run launched from the UI trains at ``torch_threads``, so lower the
pool, or set SWEET_TORCH_THREADS=1 for `dagster dev`, to launch two trainings at once there on 2 cores). On a larger
machine or a cluster raise a pool's limit with ``dagster instance concurrency set <pool> <n>``."""

TRAINING_POOL = "sweet_training"  # planner base / LoRA, video baseline, predictors
# robosuite rollouts with offscreen rendering (episodes, closed loop), and the data stage's task-state probe,
# which a data worker trains on one thread: about one core a step
SIMULATION_POOL = "sweet_simulation"
INFERENCE_POOL = "sweet_inference"  # planner and video-baseline sampling over every held-out transition

POOLS = (TRAINING_POOL, SIMULATION_POOL, INFERENCE_POOL)


def pool_limits(data_workers: int, train_workers: int = 1) -> dict[str, int]:
    """The limits a new instance needs beyond the shipped default of 1: the simulation pool admits the
    profile's data workers (each renders on about one core), the training pool its training workers."""
    return {SIMULATION_POOL: max(1, data_workers), TRAINING_POOL: max(1, train_workers)}


def main(argv: list[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(
        prog="python -m resources.pools",
        description="Set the instance's pool limits ($DAGSTER_HOME) that the profile ($SWEET_PROFILE, "
        "SWEET_CONFIG) needs: sweet_simulation admits data_workers steps, sweet_training train_workers. "
        "`make run`, `make dev` and "
        "`make rebuild-stale` call this when they create an instance.")
    parser.add_argument("--dry-run", action="store_true", help="print the limits, change nothing")
    args = parser.parse_args(argv)
    from resources.config import load_profile

    config = load_profile()
    limits = pool_limits(config.data_workers, config.train_workers)
    if not args.dry_run:
        from dagster import DagsterInstance

        storage = DagsterInstance.get().event_log_storage
        for pool, limit in limits.items():
            storage.set_concurrency_slots(pool, limit)
    for pool, limit in limits.items():
        workers = "train_workers" if pool == TRAINING_POOL else "data_workers"
        print(f"{'would set' if args.dry_run else 'set'} pool {pool} to {limit} (profile {config.profile!r}, "
              f"{workers} = {getattr(config, workers)})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
