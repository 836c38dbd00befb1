"""Operations on a materialised graph (this module's copy of the tiny graph, conftest.py's `pipeline`):
declarative automation after new episodes, and the dask executor, within one run and across runs on a
shared cluster."""

import json
from pathlib import Path

from dagster import DagsterInstance

from assets.definitions import build_definitions
from assets.main import run_pipeline


def test_new_episodes_trigger_their_downstream_through_automation(pipeline):
    """Declarative automation on the materialised graph: once every condition has been evaluated, a new
    materialisation of Lift's episodes makes the sensor request Lift's annotations, cues, probe and the
    planner (eager downstream), and no Can or Square partition."""
    from dagster import AssetKey, evaluate_automation_conditions

    store, instance = pipeline
    defs = build_definitions("tiny", store.root)
    settled = evaluate_automation_conditions(defs=defs, instance=instance)
    settled = evaluate_automation_conditions(defs=defs, instance=instance, cursor=settled.cursor)
    assert run_pipeline(defs, instance, ["lift"], stages=["data"], force=True)
    after = evaluate_automation_conditions(defs=defs, instance=instance, cursor=settled.cursor)
    # the data stage re-ran as one run: its own assets are handled; what reads them is requested
    assert after.get_num_requested(AssetKey("keyframe_annotations")) == 0
    assert after.get_num_requested(AssetKey("planner_base")) == 1
    assert set(after.get_requested_partitions(AssetKey("edited_targets"))) == {"lift"}
    assert set(after.get_requested_partitions(AssetKey("filtered_edits"))) <= {"lift"}


def test_a_launched_run_spreads_its_steps_over_two_dask_workers(pipeline, tmp_path):
    """The distributed executor on the real graph: one launched run of Lift's edits stage with
    `executor = {kind = "dask", ...}` (a local cluster of two worker processes); the planner's held-out
    evaluation, the video baseline's and the controllability measurement are independent steps, so they
    run side by side on both workers. Read back from the run's own step events."""
    import os
    import subprocess
    import sys

    from dagster import DagsterEventType, DagsterInstance, DagsterRunStatus, EventRecordsFilter

    store, _ = pipeline
    (tmp_path / "dagster").mkdir()
    (tmp_path / "dask.toml").write_text(
        '[executor]\nkind = "dask"\ncluster = {local = {n_workers = 2, threads_per_worker = 1, '
        'processes = true, dashboard_address = ":0"}}\n')
    env = {**os.environ, "DAGSTER_HOME": str(tmp_path / "dagster"), "SWEET_HOME": store.root,
           "SWEET_PROFILE": "tiny", "SWEET_CONFIG": str(tmp_path / "dask.toml"), "SWEET_TORCH_THREADS": "1"}
    done = subprocess.run([sys.executable, "-m", "dagster", "job", "execute", "-m", "assets.definitions", "-a",
                           "defs", "-j", "sweet_edits", "--tags", '{"dagster/partition": "lift"}'], env=env,
                          capture_output=True, text=True, timeout=900, cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 0, done.stderr[-3000:]
    instance = DagsterInstance.from_config(str(tmp_path / "dagster"))
    [run] = instance.get_runs()
    assert run.status == DagsterRunStatus.SUCCESS and run.tags["dagster/partition"] == "lift"
    starts = instance.get_event_records(EventRecordsFilter(event_type=DagsterEventType.STEP_START))
    pids = {r.event_log_entry.dagster_event.step_key: r.event_log_entry.dagster_event.pid for r in starts}
    assert set(pids) >= {"edited_targets", "cue_controllability", "video_baseline", "filtered_edits",
                         "mixed_dataset"}  # and the filter's asset check
    assert len(set(pids.values())) == 2 and os.getpid() not in pids.values(), pids  # two workers, not here


def test_evaluation_partitions_spread_over_a_shared_dask_cluster(pipeline, tmp_path, monkeypatch):
    """Scale-out of Table 2: two evaluation partitions (Lift's Mix predictor on seed blocks 0 and 1) launched as
    two runs at once against one existing dask cluster of two single-threaded worker processes, as a user points
    the executor at their cluster's scheduler. Each partition's step runs on a worker, not in its launcher,
    and the two run on different workers. Read back from the runs' own step events."""
    import os
    import subprocess
    import sys

    from dagster import DagsterEventType, DagsterRunStatus
    from dask.distributed import Client, LocalCluster

    store, instance = pipeline
    # seeds no other test ran: the trials run, none is reused; no video or success curve, which only add
    # rendering and snapshot trials to what the workers run
    seeds = {"eval_seed_base": 922_000, "eval_videos": 0, "eval_curve_trials": 0}
    defs = build_definitions("tiny", store.root, overrides=seeds)
    assert defs.resolve_job_def("sweet_evaluation_plans").execute_in_process(
        instance=instance, partition_key="lift").success
    (tmp_path / "dagster").mkdir()
    (tmp_path / "dagster" / "dagster.yaml").write_text("")
    # the launches share this instance: made here first, else both create its schema at once and one fails
    DagsterInstance.from_config(str(tmp_path / "dagster")).get_runs()
    # the workers' environment, as on a cluster: the same profile, configuration, store and instance
    env = {"DAGSTER_HOME": str(tmp_path / "dagster"), "SWEET_HOME": store.root, "SWEET_PROFILE": "tiny",
           "SWEET_CONFIG": str(tmp_path / "dask.toml"), "SWEET_TORCH_THREADS": "1"}
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster, \
            Client(cluster) as client:
        workers = set(client.run(os.getpid).values())
        settings = "".join(f"{k} = {v}\n" for k, v in seeds.items())
        (tmp_path / "dask.toml").write_text(f'{settings}[executor]\nkind = "dask"\n'
                                            f'cluster = {{existing = {{address = "{cluster.scheduler_address}"}}}}\n')
        env = dict(os.environ)
        launches = [subprocess.Popen(
            [sys.executable, "-m", "dagster", "job", "execute", "-m", "assets.definitions", "-a", "defs", "-j",
             "sweet_evaluation", "--tags", json.dumps({"dagster/partition": f"lift|mix@b{b}"})], env=env,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=Path(__file__).resolve().parents[1])
            for b in (0, 1)]
        outputs = [p.communicate(timeout=900)[0] for p in launches]
        assert all(p.returncode == 0 for p in launches), [o[-3000:] for o in outputs]
    other = DagsterInstance.from_config(str(tmp_path / "dagster"))
    runs = other.get_runs()
    assert sorted(r.tags["dagster/partition"] for r in runs) == ["lift|mix@b0", "lift|mix@b1"]
    assert all(r.status == DagsterRunStatus.SUCCESS for r in runs)
    pids = {r.run_id: e.dagster_event.pid for r in runs
            for e in other.all_logs(r.run_id, of_type=DagsterEventType.STEP_START)}
    # both runs executed their step (plain dagster-dask keys a task by job and step only, so the second run
    # of the same job on a shared cluster took the first's result and ran nothing)
    assert len(pids) == 2 and set(pids.values()) <= workers, (pids, workers)
    assert len(set(pids.values())) == 2, pids  # one partition per worker: they ran side by side
    for b, seed in ((0, 922_000), (1, 922_001)):
        trials = json.loads((store.path("closed_loop_eval", f"lift|mix@b{b}") / "trials.json").read_text())
        assert {t["seed"] for t in trials} == {seed}


def test_the_predictor_stage_trains_its_partitions_side_by_side(pipeline, tmp_path):
    """`train_workers = 2`: `python -m assets.main --stages predictor` trains two of the Real, Gen and Mix
    predictors side by side, one process (and run) each at one torch thread, then the third alone at two, on the
    shared instance; every partition lands, and a second launch finds them fresh."""
    import os
    import subprocess
    import sys

    from dagster import AssetKey, AssetRecordsFilter, DagsterRunStatus

    store, _ = pipeline
    root = Path(__file__).resolve().parents[1]
    (tmp_path / "dagster").mkdir()
    (tmp_path / "dagster" / "dagster.yaml").write_text((root / "resources" / "dagster.yaml").read_text())
    (tmp_path / "workers.toml").write_text("train_workers = 2\n")
    env = {**os.environ, "DAGSTER_HOME": str(tmp_path / "dagster"), "SWEET_HOME": store.root, "SWEET_PROFILE": "tiny",
           "SWEET_CONFIG": str(tmp_path / "workers.toml")}
    env.pop("SWEET_TORCH_THREADS", None)
    # the instance `make run` creates: the shipped one-per-pool limits, sweet_training raised to train_workers
    pools = subprocess.run([sys.executable, "-m", "resources.pools"], env=env, capture_output=True, text=True, cwd=root)
    assert "set pool sweet_training to 2" in pools.stdout, pools.stdout + pools.stderr
    command = [sys.executable, "-m", "assets.main", "--stages", "predictor", "--tasks", "lift"]
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=900, cwd=root)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    # two side by side at one thread each, then the third alone on both threads
    assert "2 training unit(s), 2 at a time, one process each at 1 torch thread(s)" in done.stdout, done.stdout[-3000:]
    assert "1 training unit(s), 1 at a time, one process each at 2 torch thread(s)" in done.stdout
    assert {line.split("]")[0] + "]" for line in done.stdout.splitlines() if line.startswith("[")} == {
        "[lift|real]", "[lift|gen]", "[lift|mix]"}
    instance = DagsterInstance.from_config(str(tmp_path / "dagster"))
    runs = instance.get_runs()
    assert sorted(r.tags["dagster/partition"] for r in runs) == ["lift|gen", "lift|mix", "lift|real"]
    assert all(r.status == DagsterRunStatus.SUCCESS for r in runs)
    made = {v: instance.fetch_materializations(AssetRecordsFilter(asset_key=AssetKey("trained_predictor"),
                                                                  asset_partitions=[f"lift|{v}"]), limit=1).records[0]
            for v in ("real", "gen", "mix")}
    assert len({r.run_id for r in made.values()}) == 3
    spans = sorted((instance.get_run_stats(r.run_id).start_time, instance.get_run_stats(r.run_id).end_time)
                   for r in runs)
    assert spans[1][0] < spans[0][1], spans  # the first two ran at the same time, the pool let them
    assert spans[2][0] >= max(spans[0][1], spans[1][1]) - 1, spans  # the third after both
    again = subprocess.run(command, env=env, capture_output=True, text=True, timeout=900, cwd=root)
    assert again.returncode == 0 and "training unit(s)" not in again.stdout and "up to date" in again.stdout, \
        again.stdout[-2000:]
