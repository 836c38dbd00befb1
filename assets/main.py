"""The main job: materialise the whole asset graph for every task partition, in process, into the
instance at $DAGSTER_HOME (default $SWEET_HOME/dagster, created with the shipped pool limits), so
`dagster dev` shows the runs, lineage and metadata afterwards.

    python -m assets.main [--tasks lift,can,square]
"""

import argparse
import os
import socket
import sys
from collections.abc import Callable

from dagster import DagsterInstance, Definitions

from assets.stale import needs_materialisation
from sweet_pipeline.tasks import TASK_NAMES


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m assets.main", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default=",".join(TASK_NAMES),
                        help="comma-separated task partitions of the per-task stages (default: all; the "
                        "planner always trains on every task's materialised data)")
    parser.add_argument("--stages", default=",".join(STAGES),
                        help=f"comma-separated stages to run, in order (default: all of {','.join(STAGES)})")
    parser.add_argument("--partitions", default=None,
                        help="comma-separated partition keys: run only these partitions of the chosen stages' "
                        "partitioned jobs, e.g. 'lift|mix' (default: all); the training workers use it to run "
                        "predictor partitions side by side")
    parser.add_argument("--force", action="store_true", help="re-materialise everything, fresh or not")
    parser.add_argument("--assets", default=None,
                        help="comma-separated asset names: run only these of the chosen stages' assets (default: "
                        "all); the data workers use it to run a task's episodes, then its counterfactuals and "
                        "probe, as two units")
    args = parser.parse_args(argv)
    default_dagster_home()
    from assets.definitions import defs

    config = (defs.resources or {}).get("sweet_config")
    ok = run_pipeline(defs, DagsterInstance.get(), args.tasks.split(","), args.stages.split(","), args.force,
                      data_workers=getattr(config, "data_workers", 1),
                      torch_threads=getattr(config, "torch_threads", 2),
                      train_workers=getattr(config, "train_workers", 1),
                      only=set(args.assets.split(",")) if args.assets else None,
                      only_partitions=set(args.partitions.split(",")) if args.partitions else None)
    return 0 if ok else 1


def default_dagster_home() -> None:
    """With $DAGSTER_HOME unset, use the README's default, $SWEET_HOME/dagster, and give a new one the
    shipped pool limits as `make instance` does (Dagster itself would refuse to start)."""
    import shutil
    from pathlib import Path

    from resources import pools
    from sweet_pipeline.paths import sweet_home

    if os.environ.get("DAGSTER_HOME"):
        return
    home = (sweet_home() / "dagster").resolve()
    home.mkdir(parents=True, exist_ok=True)
    os.environ["DAGSTER_HOME"] = str(home)  # the data workers this process starts inherit it
    if not (home / "dagster.yaml").exists():
        shutil.copy(Path(__file__).resolve().parents[1] / "resources" / "dagster.yaml", home / "dagster.yaml")
        pools.main([])


# stage -> its jobs, run in this order (a job holds assets of one partitioning: the evaluation's plans are per
# task, its trials per task x variant x seed block)
STAGES = {"data": ("sweet_main",), "planner": ("sweet_planner",), "edits": ("sweet_edits",),
          "predictor": ("sweet_predictor",), "evaluation": ("sweet_evaluation_plans", "sweet_evaluation"),
          "report": ("sweet_report",)}


def run_pipeline(defs: Definitions, instance: DagsterInstance, tasks: list[str],
                 stages: list[str] | None = None, force: bool = False, tags: dict[str, str] | None = None,
                 log: Callable[[str], None] | None = None, data_workers: int = 1, torch_threads: int = 2,
                 only: set[str] | None = None, train_workers: int = 1,
                 only_partitions: set[str] | None = None) -> bool:
    """Per-task data stages for each task, then the planner and video baseline (all tasks), then per-task
    edits, predictors and closed-loop evaluation, then the report.
    Only missing or stale asset partitions run (Dagster's code/data versions), unless ``force``. Every run
    gets ``tags`` and this process's launcher tags; runs an earlier, killed launch left STARTED are failed and
    their pool slots freed first. ``data_workers`` > 1 runs that many task partitions of the data stage at
    once, each as `python -m assets.main --stages data --tasks T` (so only for the Definitions that module
    loads from the environment, on $DAGSTER_HOME's instance), sharing ``torch_threads`` among them;
    ``train_workers`` > 1 does the same for the predictor stage's partitions (``TRAINING_UNITS``). ``only``
    keeps the chosen stages' assets of these names, ``only_partitions`` the partitioned jobs' partitions of
    these keys."""
    log = log or _say
    release_abandoned_runs(instance, log)
    chosen = stages or list(STAGES)
    unknown = set(chosen) - set(STAGES)
    if unknown:
        raise ValueError(f"unknown stages {sorted(unknown)}; choose from {list(STAGES)}")
    from resources import SweetConfig
    from resources.artifacts import predictor_key
    from resources.partitions import cell_key
    from sweet_pipeline.predictor.configuration_goal_diffusion import VARIANTS

    # the predictor stage is costly on a CPU: the profile names the tasks it runs on
    config = (defs.resources or {}).get("sweet_config")
    if isinstance(config, SweetConfig) and {"planner", "edits"} & set(chosen):
        preflight(config)
    predictor_tasks = [t for t in tasks if t in config.predictor_tasks] if isinstance(config, SweetConfig) else tasks
    blocks = config.eval_blocks() if isinstance(config, SweetConfig) else 1
    partitions_of = {"sweet_planner": [None], "sweet_report": [None],
                     "sweet_predictor": [predictor_key(t, v) for t in predictor_tasks for v in VARIANTS],
                     "sweet_evaluation_plans": predictor_tasks,
                     "sweet_evaluation": [cell_key(t, v, b) for t in predictor_tasks for v in VARIANTS
                                          for b in range(blocks)]}
    plan = [(job, partitions_of.get(job, tasks)) for s in STAGES if s in chosen for job in STAGES[s]]
    if only_partitions is not None:
        plan = [(job, [p for p in partitions if p is None or p in only_partitions]) for job, partitions in plan]
    graph = defs.resolve_asset_graph()
    for job_name, partitions in plan:
        if job_name == "sweet_main" and data_workers > 1 and len(partitions) > 1 and only is None:
            if not data_stage_in_processes(instance, partitions, data_workers, force, log, torch_threads):
                return False
            continue
        job = defs.resolve_job_def(job_name)
        job_keys = [k for k in graph.toposorted_asset_keys if k in job.asset_layer.executable_asset_keys
                    and (only is None or k.to_user_string() in only)]
        if not job_keys:
            continue
        if job_name in TRAINING_UNITS and train_workers > 1 and only is None and only_partitions is None:
            units = training_units(defs, instance, job_name, job_keys, partitions, force)
            if len(units) > 1:
                if not units_in_processes(units, train_workers, force, log, torch_threads):
                    return False
                continue
        for partition in partitions:
            label = f"{job.name}[{partition}]" if partition else job.name
            keys = job_keys if force else needs_materialisation(defs, instance, job_keys, partition)
            if not keys:
                log(f"== {label}: up to date, skipped")
                continue
            log(f"== materialising {label}: {', '.join(k.to_user_string() for k in keys)}")
            if set(keys) != set(job.asset_layer.executable_asset_keys):
                job_to_run = job.get_subset(asset_selection=set(keys))
            else:
                job_to_run = job
            result = job_to_run.execute_in_process(instance=instance, partition_key=partition,
                                                   tags={**(tags or {}), **launcher_tags()})
            if not result.success:
                print(f"run {result.run_id} ({label}) failed", file=sys.stderr)
                return False
            log(f"== {label}: run {result.run_id} succeeded")
    return True


def _say(line: str) -> None:
    print(line, flush=True)


# a task's data stage as units: the counterfactual exemplars need the episodes, and the task-state probe trains on
# both, so one unit re-simulates the counterfactuals and then trains the probe once the episodes are done; a worker
# that finished one task's episodes runs it while the other still renders (docs/BENCHMARKS.md)
DATA_UNITS = (("episodes", ("raw_episodes", "keyframe_annotations", "arrow_frames")),
              ("counterfactuals, then the probe", ("counterfactual_exemplars", "task_state_probe")))


def data_stage_in_processes(instance: DagsterInstance, tasks: list[str], workers: int, force: bool,
                            log: Callable[[str], None], torch_threads: int = 2) -> bool:
    """The data stage of ``tasks`` on ``workers`` processes at a time: rendering takes about one core a process,
    so two run side by side at full speed each on 2 cores (docs/BENCHMARKS.md). Each task is ``DATA_UNITS``: its
    episodes (`python -m assets.main --stages data --tasks T --assets ...`), then its counterfactual exemplars
    and its task-state probe (trained on both); a free worker takes the next task's episodes first, else a unit
    whose episodes are done, so no core waits while those and the next task's episodes could share the machine.
    Each process trains on ``torch_threads // workers`` threads (unless $SWEET_TORCH_THREADS says otherwise), so a
    probe does not take a renderer's core. Output lines are prefixed with the task."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from resources.pools import SIMULATION_POOL

    limit = instance.event_log_storage.get_concurrency_info(SIMULATION_POOL).limit
    if limit is not None and limit < workers:
        log(f"== note: the {SIMULATION_POOL} pool allows {limit} step(s) at a time, so the {workers} data workers "
            f"will queue; raise it with `dagster instance concurrency set {SIMULATION_POOL} {workers}`")
    env = dict(os.environ)
    env.setdefault("SWEET_TORCH_THREADS", str(max(1, torch_threads // workers)))

    def run_unit(task: str, assets: tuple[str, ...]) -> bool:
        return _run_unit(task, ["--stages", "data", "--tasks", task, "--assets", ",".join(assets)], force, env, log)

    pending = [(task, 0) for task in tasks]  # (task, unit index); episodes in task order first
    ready_units: list[tuple[str, int]] = []
    failed: list[str] = []
    lock = threading.Condition()
    running = 0

    def worker() -> None:
        nonlocal running
        while True:
            with lock:
                while not pending and not ready_units and running:
                    lock.wait()
                if not pending and not ready_units:
                    return
                task, unit = pending.pop(0) if pending else ready_units.pop(0)
                running += 1
            ok = run_unit(task, DATA_UNITS[unit][1])
            with lock:
                running -= 1
                if not ok:
                    failed.append(task)
                elif unit == 0:  # every later unit needs only the episodes
                    ready_units.extend((task, later) for later in range(1, len(DATA_UNITS)))
                lock.notify_all()

    log(f"== data stage for {', '.join(tasks)}: {workers} task partitions at a time, one process each "
        f"(episodes, then the counterfactual exemplars and the task-state probe)")
    with ThreadPoolExecutor(max_workers=workers) as pool:
        for future in [pool.submit(worker) for _ in range(workers)]:
            future.result()
    if failed:
        print(f"the data stage failed for {', '.join(failed)} (its lines above, prefixed [task])", file=sys.stderr)
    return not failed


# training jobs whose independent units `make run` can run side by side (``train_workers``): the predictor stage's
# partitions. On 2 cores two trainings at one torch thread each do ~1.4x the work of one at two (docs/BENCHMARKS.md,
# thirty-ninth session). The planner stage has no such units: the video model trains for the planner's measured
# seconds, so it follows planner_lora.
TRAINING_UNITS = ("sweet_predictor",)


def training_units(defs: Definitions, instance: DagsterInstance, job_name: str, job_keys: list,
                   partitions: list[str], force: bool) -> list[tuple[str, list[str]]]:
    """The partitions of ``job_name`` that need materialising, as (label, `assets.main` arguments) each."""
    stage = next(s for s, jobs in STAGES.items() if job_name in jobs)
    return [(partition, ["--stages", stage, "--tasks", partition.split("|")[0], "--partitions", partition])
            for partition in partitions
            if force or needs_materialisation(defs, instance, job_keys, partition)]


def _run_unit(label: str, arguments: list[str], force: bool, env: dict, log: Callable[[str], None]) -> bool:
    """``python -m assets.main ARGUMENTS`` in a process of its own, its output lines prefixed with ``label``."""
    import subprocess

    command = [sys.executable, "-m", "assets.main", *arguments] + (["--force"] if force else [])
    with subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env) as proc:
        for line in proc.stdout:
            log(f"[{label}] {line.rstrip()}")
    return proc.returncode == 0


def units_in_processes(units: list[tuple[str, list[str]]], workers: int, force: bool, log: Callable[[str], None],
                       torch_threads: int = 2) -> bool:
    """Run independent ``units`` (label, `assets.main` arguments) ``workers`` at a time, one process each at
    ``torch_threads // workers`` torch threads (unless $SWEET_TORCH_THREADS says otherwise). The units that do
    not fill a last round of ``workers`` run after the others, on the whole machine: the third of three
    predictors alone at one thread took 305 s where its two siblings side by side took 257 s each
    (docs/BENCHMARKS.md, fortieth session). Every unit runs even if another fails; the stage fails if any did."""
    from concurrent.futures import ThreadPoolExecutor

    def run_round(batch: list[tuple[str, list[str]]], at_once: int) -> list[bool]:
        env = dict(os.environ)
        env.setdefault("SWEET_TORCH_THREADS", str(max(1, torch_threads // at_once)))
        log(f"== {len(batch)} training unit(s), {at_once} at a time, one process each at "
            f"{env['SWEET_TORCH_THREADS']} torch thread(s): {', '.join(label for label, _ in batch)}")
        with ThreadPoolExecutor(max_workers=at_once) as pool:
            return list(pool.map(lambda unit: _run_unit(unit[0], unit[1], force, env, log), batch))

    workers = max(1, min(workers, len(units)))
    tail = len(units) % workers if len(units) > workers else 0
    results = run_round(units[:len(units) - tail], workers)
    if tail:
        results += run_round(units[len(units) - tail:], tail)
    failed = [label for (label, _), ok in zip(units, results) if not ok]
    if failed:
        print(f"training unit(s) {', '.join(failed)} failed (their lines above, prefixed [unit])", file=sys.stderr)
    return not failed


LAUNCHER_TAG, HOST_TAG, PID_TAG = "sweet/launcher", "sweet/host", "sweet/pid"
IN_PROCESS = "in-process"  # make run, sweet rebuild, the retraining job: runs executed inside this process


def launcher_tags() -> dict[str, str]:
    """Who runs the in-process job: a run whose launching process is gone is known to be dead."""
    return {LAUNCHER_TAG: IN_PROCESS, HOST_TAG: socket.gethostname(), PID_TAG: str(os.getpid())}


def release_abandoned_runs(instance: DagsterInstance, log: Callable[[str], None] | None = None) -> list[str]:
    """In-process runs whose launching process on this host no longer exists (a session killed mid-stage):
    they stay STARTED and keep their concurrency-pool slots, which would block every later run of that
    pool for good. Mark each failed and free its slots (a ``log`` line each); returns their run ids."""
    from dagster import DagsterRunStatus, RunsFilter

    abandoned = []
    for run in instance.get_runs(RunsFilter(statuses=[DagsterRunStatus.STARTING, DagsterRunStatus.STARTED],
                                            tags={LAUNCHER_TAG: IN_PROCESS})):
        if run.tags.get(HOST_TAG) != socket.gethostname() or _alive(int(run.tags.get(PID_TAG, "0"))):
            continue
        instance.report_run_failed(run, message=f"its launching process {run.tags.get(PID_TAG)} is gone")
        instance.event_log_storage.free_concurrency_slots_for_run(run.run_id)
        (log or _say)(f"== run {run.run_id} was left running by a launch that is gone: marked failed, its pool "
                      "slots freed")
        abandoned.append(run.run_id)
    return abandoned


def _alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def preflight(config) -> None:
    """Check the configured backends before any stage runs: an unknown name, a device this machine lacks or
    a missing / incomplete local weight directory fails here, naming the path and the file expected, not
    after the data stages have run."""
    from sweet_pipeline.backends import make_backend

    make_backend("planner", config.planner_backend, config.planner_backend_settings()).check_weights()
    make_backend("video", config.video_backend, config.video_backend_settings()).check_weights()


if __name__ == "__main__":
    sys.exit(main())
