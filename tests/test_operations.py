"""Operating the graph: concurrency pools and the shipped instance configuration, the retraining
schedule, and the clean-up of runs a killed launch left holding pool slots."""

import os
import subprocess
import sys
from datetime import UTC, datetime
from pathlib import Path

import pytest
import yaml
from dagster import AssetKey, DagsterRunStatus, build_schedule_context, instance_for_test

from assets.definitions import build_definitions
from assets.main import HOST_TAG, IN_PROCESS, LAUNCHER_TAG, PID_TAG, launcher_tags, release_abandoned_runs
from resources.pools import INFERENCE_POOL, POOLS, SIMULATION_POOL, TRAINING_POOL

SHIPPED_INSTANCE = Path(__file__).resolve().parents[1] / "resources" / "dagster.yaml"
POOL_OF = {"raw_episodes": SIMULATION_POOL, "closed_loop_eval": SIMULATION_POOL, "evaluation_plans": SIMULATION_POOL,
           "replay_baseline": SIMULATION_POOL, "counterfactual_exemplars": SIMULATION_POOL,
           "planner_base": TRAINING_POOL, "planner_lora": TRAINING_POOL, "task_state_probe": SIMULATION_POOL,
           "video_baseline_model": TRAINING_POOL, "trained_predictor": TRAINING_POOL,
           "edited_targets": INFERENCE_POOL, "video_baseline": INFERENCE_POOL, "cue_controllability": INFERENCE_POOL}


def test_heavy_assets_name_their_pool_and_the_shipped_instance_limits_each_to_one():
    defs = build_definitions("tiny", "/tmp/unused-home")
    for name, pool in POOL_OF.items():
        assert defs.resolve_assets_def(AssetKey(name)).op.pool == pool, name
    light = ("keyframe_annotations", "arrow_frames", "filtered_edits", "mixed_dataset", "evaluation_report")
    assert all(defs.resolve_assets_def(AssetKey(n)).op.pool is None for n in light)
    with instance_for_test(overrides=yaml.safe_load(SHIPPED_INSTANCE.read_text())) as instance:
        for pool in POOLS:
            info = instance.event_log_storage.get_concurrency_info(pool)
            assert info.limit == 1 and info.using_default_limit, pool  # slots are made at first claim


def test_a_new_instance_gets_the_simulation_pool_the_profile_needs(tmp_path):
    """`make run` creates the instance with `python -m resources.pools`: sweet_simulation admits the
    profile's data workers (cpu: 2), sweet_training its training workers (cpu: 2), sweet_inference keeps the
    shipped 1."""
    (tmp_path / "dagster.yaml").write_text(SHIPPED_INSTANCE.read_text())
    env = {**os.environ, "DAGSTER_HOME": str(tmp_path), "SWEET_PROFILE": "cpu"}
    done = subprocess.run([sys.executable, "-m", "resources.pools"], env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "set pool sweet_simulation to 2 (profile 'cpu', data_workers = 2)" in done.stdout
    assert "set pool sweet_training to 2 (profile 'cpu', train_workers = 2)" in done.stdout
    from dagster import DagsterInstance

    with DagsterInstance.from_config(str(tmp_path)) as instance:
        assert instance.event_log_storage.get_concurrency_info(SIMULATION_POOL).slot_count == 2
        assert instance.event_log_storage.get_concurrency_info(TRAINING_POOL).slot_count == 2
        assert instance.event_log_storage.get_concurrency_info(INFERENCE_POOL).limit == 1


def test_the_main_job_without_dagster_home_makes_the_readme_default(tmp_path):
    """`python -m assets.main` with $DAGSTER_HOME unset uses $SWEET_HOME/dagster, with the shipped
    instance file and the profile's simulation pool, instead of Dagster's refusal to start."""
    env = {k: v for k, v in os.environ.items() if k != "DAGSTER_HOME"}
    env |= {"SWEET_HOME": str(tmp_path / "store"), "SWEET_PROFILE": "cpu"}
    code = ("import os; from assets.main import default_dagster_home; default_dagster_home(); "
            "print(os.environ['DAGSTER_HOME'])")
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    home = tmp_path / "store" / "dagster"
    assert done.stdout.strip().splitlines()[-1] == str(home.resolve())
    assert (home / "dagster.yaml").read_text() == SHIPPED_INSTANCE.read_text()
    from dagster import DagsterInstance

    with DagsterInstance.from_config(str(home)) as instance:
        assert instance.event_log_storage.get_concurrency_info(SIMULATION_POOL).slot_count == 2


def test_the_weekly_schedule_launches_the_retraining_job():
    defs = build_definitions("tiny", "/tmp/unused-home")
    schedule = defs.resolve_schedule_def("weekly_retraining")
    assert schedule.job_name == "sweet_retraining" and schedule.cron_schedule == "0 3 * * 0"
    with instance_for_test() as instance:
        context = build_schedule_context(instance=instance,
                                         scheduled_execution_time=datetime(2026, 12, 20, 3, tzinfo=UTC))
        requests = schedule.evaluate_tick(context).run_requests
    assert [r.run_key for r in requests] == ["retraining-20261220"]
    job = defs.resolve_job_def("sweet_retraining")
    assert [n.name for n in job.nodes] == ["rebuild_stale_stages"]


def test_a_run_left_by_a_killed_launch_is_failed_and_frees_its_pool_slot():
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    with instance_for_test(overrides=yaml.safe_load(SHIPPED_INSTANCE.read_text())) as instance:
        defs = build_definitions("tiny", "/tmp/unused-home")
        job = defs.resolve_job_def("sweet_evaluation")
        abandoned = instance.create_run_for_job(job, status=DagsterRunStatus.STARTED, tags={
            LAUNCHER_TAG: IN_PROCESS, HOST_TAG: launcher_tags()[HOST_TAG], PID_TAG: str(dead.pid)})
        alive = instance.create_run_for_job(job, status=DagsterRunStatus.STARTED, tags=launcher_tags())
        storage = instance.event_log_storage
        storage.initialize_concurrency_limit_to_default(SIMULATION_POOL)  # what the executor does at first use
        assert storage.claim_concurrency_slot(SIMULATION_POOL, abandoned.run_id, "closed_loop_eval").is_claimed
        assert not storage.claim_concurrency_slot(SIMULATION_POOL, alive.run_id, "closed_loop_eval").is_claimed

        assert release_abandoned_runs(instance) == [abandoned.run_id]
        assert instance.get_run_by_id(abandoned.run_id).status == DagsterRunStatus.FAILURE
        assert instance.get_run_by_id(alive.run_id).status == DagsterRunStatus.STARTED  # its process is this one
        assert storage.claim_concurrency_slot(SIMULATION_POOL, alive.run_id, "closed_loop_eval").is_claimed
    assert os.getpid() == int(launcher_tags()[PID_TAG])


def test_the_kubernetes_deployment_loads_and_validates(monkeypatch):
    """resources/k8s: sweet.toml over the paper profile gives the k8s_job_executor a configuration its own
    schema accepts, with a GPU limit and a GPU node selector on every training step (named after real
    steps of the graph); values.yaml (Dagster's Helm chart), pvc.yaml and sweet.toml agree on the
    volume, its mount, the namespace and the code location."""
    from dagster_k8s.job import UserDefinedDagsterK8sConfig

    k8s = SHIPPED_INSTANCE.parent / "k8s"
    monkeypatch.setenv("SWEET_CONFIG", str(k8s / "sweet.toml"))
    defs = build_definitions("paper", "/tmp/unused-home")
    config = defs.resources["sweet_config"]
    executor = defs.resolve_job_def("sweet_planner").executor_def
    assert executor.name == "k8s"
    steps = config.executor["per_step_k8s_config"]
    graph = {k.to_user_string() for k in defs.resolve_asset_graph().toposorted_asset_keys}
    assert set(steps) <= graph
    training = {name for name, pool in POOL_OF.items() if pool == TRAINING_POOL}
    assert training <= set(steps)
    for name in training:
        parsed = UserDefinedDagsterK8sConfig.from_dict(steps[name])
        assert parsed.container_config["resources"]["limits"]["nvidia.com/gpu"] == "1", name
        assert parsed.pod_spec_config["node_selector"], name
    shared = config.executor["step_k8s_config"]
    [mount] = shared["container_config"]["volume_mounts"]
    [volume] = shared["pod_spec_config"]["volumes"]
    pvc = yaml.safe_load((k8s / "pvc.yaml").read_text())
    values = yaml.safe_load((k8s / "values.yaml").read_text())
    [deployment] = values["dagster-user-deployments"]["deployments"]
    env = {e["name"]: e["value"] for e in deployment["env"]}
    assert volume["persistent_volume_claim"]["claim_name"] == pvc["metadata"]["name"] == \
        deployment["volumes"][0]["persistentVolumeClaim"]["claimName"]
    assert env["SWEET_HOME"].startswith(mount["mount_path"] + "/")
    assert deployment["volumeMounts"][0]["mountPath"] == mount["mount_path"]
    assert config.planner_options["model_path"].startswith(mount["mount_path"] + "/")
    assert pvc["metadata"]["namespace"] == config.executor["job_namespace"] == \
        values["runLauncher"]["config"]["k8sRunLauncher"]["jobNamespace"]
    assert env["SWEET_PROFILE"] == "paper" and env["SWEET_CONFIG"].endswith("resources/k8s/sweet.toml")
    assert deployment["dagsterApiGrpcArgs"] == ["--module-name", "assets.definitions", "--attribute", "defs"]


def test_pooled_steps_run_on_dask_workers(tmp_path):
    """The dask executor with steps that name pools: plain dagster-dask 0.29.27 fails such a run before any
    step (dask walks the run's RunOpConcurrency record); ours runs both steps, each on a worker process."""
    from dagster import DagsterInstance, DagsterRunStatus

    home = tmp_path / "dagster"
    home.mkdir()
    (home / "dagster.yaml").write_text(SHIPPED_INSTANCE.read_text())
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "DAGSTER_HOME": str(home), "PYTHONPATH": f"{root}:{root / 'tests'}"}
    done = subprocess.run([sys.executable, "-m", "dagster", "job", "execute", "-m", "pooled_defs", "-a", "defs",
                           "-j", "pooled"], env=env, capture_output=True, text=True, timeout=300, cwd=root)
    assert done.returncode == 0, done.stderr[-2000:]
    instance = DagsterInstance.from_config(str(home))
    [run] = instance.get_runs()
    assert run.status == DagsterRunStatus.SUCCESS
    pids = {name: instance.get_latest_materialization_event(AssetKey(name)).asset_materialization.metadata["pid"].value
            for name in ("trains", "simulates")}
    assert os.getpid() not in pids.values()


def test_the_data_stage_runs_two_task_partitions_at_once(tmp_path):
    """`data_workers = 2`: `python -m assets.main --stages data` runs the task partitions two at a time, one
    process each (rendering takes about a core a process), one torch thread each, on the shared instance;
    each task's episodes are one run, and its counterfactual exemplars and then its probe (trained on both)
    another, after them; every task's data lands."""
    from dagster import AssetKey, AssetRecordsFilter, DagsterInstance, DagsterRunStatus

    from resources import ArtifactStore

    home = tmp_path / "dagster"
    home.mkdir()
    (tmp_path / "workers.toml").write_text("data_workers = 2\n")
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "DAGSTER_HOME": str(home), "SWEET_HOME": str(tmp_path / "store"), "SWEET_PROFILE": "tiny",
           "SWEET_CONFIG": str(tmp_path / "workers.toml")}
    done = subprocess.run([sys.executable, "-m", "assets.main", "--stages", "data"], env=env, capture_output=True,
                          text=True, timeout=900, cwd=root)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert "2 task partitions at a time" in done.stdout
    # the two processes share the machine's 2 torch threads: one each for their probes
    assert done.stdout.count("1 torch thread(s)") == 3, done.stdout[-3000:]
    assert {line.split("]")[0] + "]" for line in done.stdout.splitlines() if line.startswith("[")} == {
        "[lift]", "[can]", "[square]"}
    store = ArtifactStore(root=str(tmp_path / "store"))
    assert all(store.data_version("arrow_frames", t) for t in ("lift", "can", "square"))
    instance = DagsterInstance.from_config(str(home))
    runs = instance.get_runs()
    assert sorted(r.tags["dagster/partition"] for r in runs) == sorted(2 * ["can", "lift", "square"])
    assert all(r.status == DagsterRunStatus.SUCCESS for r in runs)
    for task in ("lift", "can", "square"):
        made = {name: instance.fetch_materializations(AssetRecordsFilter(asset_key=AssetKey(name),
                                                                         asset_partitions=[task]), limit=1).records[0]
                for name in ("raw_episodes", "arrow_frames", "task_state_probe", "counterfactual_exemplars")}
        # the episodes (with their cue frames) are one run; the counterfactuals, then the probe, another after it
        assert made["raw_episodes"].run_id == made["arrow_frames"].run_id != made["task_state_probe"].run_id
        assert made["counterfactual_exemplars"].run_id == made["task_state_probe"].run_id
        assert made["task_state_probe"].timestamp > made["counterfactual_exemplars"].timestamp > \
            made["raw_episodes"].timestamp


def test_evaluation_partitions_name_a_variant_and_a_seed_block():
    """The closed loop's keys, the seeds each block holds, and which parent partitions feed which."""
    from assets.stale import _related
    from resources.config import load_profile
    from resources.partitions import cell_key, evaluation_cells, parse_cell

    assert evaluation_cells(2) == ["real@b0", "real@b1", "gen@b0", "gen@b1", "mix@b0", "mix@b1"]
    assert parse_cell(cell_key("can", "mix", 3)) == ("can", "mix", 3)
    with pytest.raises(ValueError, match="not an evaluation partition"):
        parse_cell("lift|mix")
    config = load_profile("cpu", {"eval_trials": 60, "eval_block_trials": 25})
    assert config.eval_blocks() == 3 and config.block_slice(2) == slice(50, 60)
    assert load_profile("cpu", {"eval_trials": 60, "eval_block_trials": 0}).eval_blocks() == 1
    assert _related("lift|mix", "lift|mix@b0") and not _related("lift|real", "lift|mix@b0")
    assert _related("lift", "lift|gen@b1") and not _related("can", "lift|gen@b1")
