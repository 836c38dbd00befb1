"""The executor of launched runs (`dagster dev`, the schedule, sensors, backfills), chosen by the profile's
``executor`` setting: ``{kind = "<name>", <that executor's own configuration>}``.

- ``multiprocess`` (default): Dagster's multiprocess executor, one process per step on this machine.
- ``dask``: dagster-dask's executor; every step runs on a dask cluster, e.g.
  ``{kind = "dask", cluster = {existing = {address = "tcp://scheduler:8786"}}}`` or
  ``cluster = {local = {n_workers = 2, threads_per_worker = 1}}`` (a cluster per run on this machine).
- ``k8s``: dagster-k8s's ``k8s_job_executor``; every step is a Kubernetes Job (docs/OPERATIONS.md, with the
  deployment in ``resources/k8s/``).

The configuration is checked against the executor's own schema when the definitions load, so a typo names
the setting instead of failing at launch. `make run` and `sweet rebuild` execute in process and ignore it."""

from typing import Any

from dagster import ExecutorDefinition, multiprocess_executor

EXECUTOR_KINDS = ("multiprocess", "dask", "k8s")


def executor_definition(kind: str) -> ExecutorDefinition:
    """The executor named ``kind``; the distributed ones are imported only when chosen."""
    if kind == "multiprocess":
        return multiprocess_executor
    if kind == "dask":
        return pool_safe_dask_executor()
    if kind == "k8s":
        from dagster_k8s import k8s_job_executor

        return k8s_job_executor
    raise ValueError(f"setting executor.kind = {kind!r}: choose one of {', '.join(EXECUTOR_KINDS)}")


def executor_for(settings: dict[str, Any]) -> ExecutorDefinition:
    """The configured executor for the ``executor`` setting, its configuration validated now."""
    from dagster._config import process_config

    options = dict(settings)
    kind = options.pop("kind", "multiprocess")
    definition = executor_definition(kind)
    checked = process_config(definition.config_schema.config_type, options)
    if not checked.success:
        problems = "; ".join(e.message for e in checked.errors)
        raise ValueError(f"setting executor (kind {kind}): {problems}")
    return definition.configured(options) if options else definition


def pool_safe_dask_executor() -> ExecutorDefinition:
    """dagster-dask's executor, with two fixes.

    - dagster-dask 0.29.27 hands the whole DagsterRun to ``client.submit``, and dask walks every NamedTuple
      inside it. A run whose steps name a concurrency pool (ours all do) carries a ``RunOpConcurrency``
      record that refuses iteration, so the run failed before any step ("Iteration is not allowed on
      `@record` RunOpConcurrency"; dask 2024.10 to 2026.11). That record feeds the run queue's pool checks,
      which are over by the time steps execute, and dask workers do not enforce pools anyway (dask's own
      resources do). So the run handed to dask leaves it out.
    - It names each dask task ``<job>.<step>``. On a shared (``existing``) cluster, two runs of one job at
      once, e.g. two partitions of the closed loop, submit the same key; dask takes the second for the
      first, so the second run "succeeds" without executing its step (measured: RUN_SUCCESS, no
      STEP_START). Here the job name dask sees carries the run id, so every run's tasks are its own."""
    import copy

    from dagster import executor, multiple_process_executor_requirements
    from dagster_dask.executor import DaskExecutor, dask_executor
    from dagster_shared.record import copy as copy_record

    class PoolSafeDaskExecutor(DaskExecutor):
        def execute(self, plan_context, execution_plan):
            run = plan_context.dagster_run
            plan_context = copy.copy(plan_context)
            if run.run_op_concurrency is not None:
                plan_context._plan_data = plan_context._plan_data._replace(  # noqa: SLF001
                    dagster_run=copy_record(run, run_op_concurrency=None))
            plan_context.__class__ = _run_scoped(type(plan_context), run.run_id)
            return super().execute(plan_context, execution_plan)

    @executor(name="dask", config_schema=dask_executor.config_schema,
              requirements=multiple_process_executor_requirements())
    def sweet_dask_executor(init_context):
        ((cluster_type, cluster_configuration),) = init_context.executor_config["cluster"].items()
        return PoolSafeDaskExecutor(cluster_type, cluster_configuration)

    return sweet_dask_executor


def _run_scoped(context_class: type, run_id: str) -> type:
    """``context_class`` whose ``job_name`` carries ``run_id``: dagster-dask keys its tasks by it."""

    class RunScopedContext(context_class):
        @property
        def job_name(self) -> str:
            return f"{self.dagster_run.job_name}.{run_id}"

    return RunScopedContext
