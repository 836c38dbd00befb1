"""Closed-loop execution in robosuite: plan keyframes, then track each with action chunks.

Protocol (paper + release, our seeds): reset to the initial state of ``seed`` (or, for a robomimic
source, the authors' protocol: reset, restore a held-out demo's first state), 10 zero-action
warm-up steps, then the subgoals in order, each with the task spec's step budget (the authors' for
recorded demos; for the scripted ground truth its ``scripted_step_budgets`` where set, which fit
what the expert can do); the predictor
sees the current frame, proprioception and the current target keyframe and returns a chunk whose
first ``n_action_steps`` actions are executed before it is asked again (receding horizon).
Success = the env's own check at any step of the last subgoal. Endpoint error = squared distance
(m^2) between the eef at the end of subgoal m and the eef at the ground-truth keyframe k_m, for every
subgoal but the last.

The ground truth of a seed comes from the scripted expert run from the same initial state (no
camera; only its keyframe states are rendered). It provides the "real" targets, the cue of each
transition (the expert's gripper path, standing in for a user's arrow) and the keyframe eef positions.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from sweet_pipeline.keyframes.annotate import EpisodeAnnotation, annotate_from_phases
from sweet_pipeline.planner.arrow_providers import from_annotation, from_scene, language_only
from sweet_pipeline.planner.base import ArrowCue, PlanStep, edit, plan
from sweet_pipeline.sim.env import WRIST_CAMERA, SimEnv, project_points
from sweet_pipeline.sim.rollout import observation_arrays, run_expert, scene_gripper_points, warm_up

TARGET_TYPES = ("generated", "real")
MODES = ("one-shot", "feedback")
CUE_SOURCES = ("expert", "scene", "none")  # the seed's expert path, the scene's poses, language only


@dataclass
class Reference:
    seed: int
    expert_success: bool
    annotation: EpisodeAnnotation
    keyframes: np.ndarray  # (M+1, H, W, 3) rendered real keyframes k_0..k_M
    keyframe_eef: np.ndarray  # (M+1, 3)


def demo_reference(sim: SimEnv, episode, index: int) -> Reference:
    """A held-out recorded demo as the ground truth (the authors' protocol): its phase keyframes, their
    frames re-rendered from the demo's states, and their eef positions; ``seed`` is the demo's index."""
    camera = sim.camera_matrix()
    annotation = annotate_from_phases(sim.spec, episode, index, camera, sim.image_size)
    idx = annotation.keyframe_indices
    return Reference(index, True, annotation, sim.render_states(episode.require("sim_states", "the closed loop")[idx]),
                     episode.eef_pos[idx])


def expert_reference(sim: SimEnv, seed: int, noise_std: float = 0.08) -> Reference:
    """The scripted expert from ``seed``'s initial state: real keyframes, cues and eef positions."""
    episode, success = run_expert(sim, seed, noise_std=noise_std)
    camera = sim.camera_matrix()
    annotation = annotate_from_phases(sim.spec, episode, -1, camera, sim.image_size)
    idx = annotation.keyframe_indices
    return Reference(seed, success, annotation, sim.render_states(episode.sim_states[idx]), episode.eef_pos[idx])


@dataclass
class TrialResult:
    task: str
    seed: int
    target: str
    mode: str
    success: bool
    success_step: int | None  # control step (after warm-up) where the check first held
    endpoint_sq_errors: list[float]  # m^2, one per subgoal but the last
    steps: int
    seconds: float
    plan_seconds: float
    expert_success: bool
    video: str | None = None
    cues: str = "expert"  # where the plan's cues came from (CUE_SOURCES)
    extra: dict = field(default_factory=dict)
    # where a failure happened: how high the object ever rose above its start (m; a grasp that never
    # lifted it fails before any carry), and the gripper-object distance at the end (m; a placed object
    # counts only once the gripper has let go)
    object_lift_m: float | None = None
    end_gripper_object_m: float | None = None

    @property
    def endpoint_mse(self) -> float | None:
        return float(np.mean(self.endpoint_sq_errors)) if self.endpoint_sq_errors else None

    def to_json(self) -> dict:
        return {**asdict(self), "endpoint_mse": self.endpoint_mse}


class _Video:
    """agentview | current target keyframe, side by side, MP4 (OpenCV's mp4v, no FFmpeg needed)."""

    def __init__(self, path: Path, size: int, fps: int = 20) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (2 * size, size))
        self.size = size

    def add(self, frame: np.ndarray, goal: np.ndarray, label: str) -> None:
        goal = cv2.resize(goal, (self.size, self.size), interpolation=cv2.INTER_AREA)
        tile = np.concatenate([frame, goal], 1).copy()
        cv2.putText(tile, label, (self.size + 3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
        self.writer.write(cv2.cvtColor(tile, cv2.COLOR_RGB2BGR))

    def close(self) -> None:
        self.writer.release()


def proprioception(obs: dict, sim: SimEnv) -> np.ndarray:
    """The predictor's state input from a live observation: eef position, quaternion, gripper qpos."""
    o = observation_arrays(sim, obs)
    return np.concatenate([o["eef_pos"], o["eef_quat"], o["gripper_qpos"]]).astype(np.float32)


def plan_targets(planner, o0: np.ndarray, reference: Reference, seed: int,
                 steps: list[PlanStep] | None = None) -> list[np.ndarray]:
    """One-shot plan k_1..k_M from the first observation; cues from the seed's expert path unless
    ``steps`` are given."""
    return plan(planner, o0, steps or from_annotation(reference.annotation), seed=seed)[1:]


def cue_steps(sim: SimEnv, obs: dict, reference: Reference, cues: str = "expert") -> list[PlanStep]:
    """The plan's prompts and cues: ``expert`` = the seed's recorded expert path (the protocol of the
    tables), ``scene`` = computed from the object and target poses now (the user-specified mode in
    simulation), ``none`` = language only."""
    if cues == "expert":
        return from_annotation(reference.annotation)
    if cues == "scene":
        return from_scene(sim.spec, scene_gripper_points(sim, obs))
    if cues == "none":
        return language_only(sim.spec)
    raise ValueError(f"cues must be one of {CUE_SOURCES}; got {cues!r}")


def _replan_step(planner, sim: SimEnv, frame: np.ndarray, eef: np.ndarray, step: PlanStep, seed: int) -> np.ndarray:
    # feedback: the next keyframe is edited from the actual frame; the cue starts at the gripper's
    # actual image position and ends where the reference cue ends
    start = project_points(eef[None], sim.camera_matrix(), sim.image_size)[0] / sim.image_size
    cue = step.arrow
    if cue is not None:
        cue = ArrowCue((float(start[0]), float(start[1])), cue.end_point, cue.gripper_transition, cue.cue)
    return edit(planner, frame, step.prompt, cue, seed=seed)


def run_trial(sim: SimEnv, policy, seed: int, target: str = "generated", planner=None, mode: str = "one-shot",
              reference: Reference | None = None, video: Path | None = None, sample_seed: int = 0,
              expert_noise: float = 0.08, plan: list[np.ndarray] | None = None,
              plan_seconds: float = 0.0, cues: str = "expert", initial_state: np.ndarray | None = None) -> TrialResult:
    """One closed-loop trial. ``policy`` is a :class:`GoalPolicy`; ``planner`` is needed for generated
    targets (unless the one-shot ``plan`` k_1..k_M of this seed is given) and for the feedback mode."""
    if target not in TARGET_TYPES or mode not in MODES:
        raise ValueError(f"target must be one of {TARGET_TYPES}, mode one of {MODES}; got {target!r}, {mode!r}")
    if ((target == "generated" and plan is None) or mode == "feedback") and planner is None:
        raise ValueError(f"target={target!r}, mode={mode!r} needs a planner")
    spec = sim.spec
    t_start = time.perf_counter()
    reference = reference or expert_reference(sim, seed, expert_noise)
    obs = warm_up(sim, seed, initial_state)
    frame = sim.render()
    steps_plan = cue_steps(sim, obs, reference, cues)
    if target == "real":
        targets, plan_seconds = list(reference.keyframes[1:]), 0.0
    elif plan is not None:
        targets = list(plan)
    else:
        t0 = time.perf_counter()
        targets = plan_targets(planner, frame, reference, seed=sample_seed, steps=steps_plan)
        plan_seconds = time.perf_counter() - t0
    gen = torch.Generator().manual_seed(sample_seed * 100_003 + seed)
    writer = _Video(video, sim.image_size) if video else None
    n_exec = policy.settings.n_action_steps
    n_obs = policy.settings.n_obs_steps
    # the eye-in-hand view is rendered at the predictor's own side, and only when it observes one
    wrist_view = ((lambda: sim.render(policy.settings.image_size, WRIST_CAMERA))
                  if policy.settings.wrist_camera else None)
    success, success_step, errors, total = False, None, [], 0
    object_key = spec.object_obs[0]
    object_z0, object_lift = float(obs[object_key][2]), 0.0
    budgets = spec.step_budgets(scripted=initial_state is None)
    last = len(budgets) - 1
    used_goals = []
    for m, budget in enumerate(budgets):
        goal = targets[m]
        if mode == "feedback" and m > 0:
            t0 = time.perf_counter()
            goal = _replan_step(planner, sim, frame, np.asarray(obs["robot0_eef_pos"]), steps_plan[m],
                                sample_seed + m)
            plan_seconds += time.perf_counter() - t0
        used_goals.append(goal)
        history_f, history_s = [frame] * n_obs, [proprioception(obs, sim)] * n_obs
        history_w = [wrist_view()] * n_obs if wrist_view else None
        t = 0
        while t < budget and not success:
            chunk = policy.predict_chunk(np.stack(history_f[-n_obs:]), np.stack(history_s[-n_obs:]), goal, gen,
                                         wrist=np.stack(history_w[-n_obs:]) if history_w else None)
            executed = chunk[: min(n_exec, budget - t)]
            for i, action in enumerate(executed):
                obs = sim.step(action)
                t += 1
                total += 1
                object_lift = max(object_lift, float(obs[object_key][2]) - object_z0)
                # render only what is used: the frames the next chunk observes, or every frame for a video
                if writer is not None or i >= len(executed) - n_obs:
                    frame = sim.render()
                    if writer:
                        writer.add(frame, goal, f"subgoal {m + 1}/{last + 1}")
                    history_f.append(frame)
                    history_s.append(proprioception(obs, sim))
                    if history_w is not None:
                        history_w.append(wrist_view())
                if m == last and sim.success():
                    success, success_step = True, total
                    break
        if m < last:
            errors.append(float(np.sum((np.asarray(obs["robot0_eef_pos"]) - reference.keyframe_eef[m + 1]) ** 2)))
    if writer:
        writer.close()
    gap = float(np.linalg.norm(np.asarray(obs["robot0_eef_pos"]) - np.asarray(obs[object_key])))
    return TrialResult(spec.name, seed, target, mode, success, success_step, errors, total,
                       time.perf_counter() - t_start, plan_seconds, reference.expert_success,
                       str(video) if video else None, cues, object_lift_m=object_lift, end_gripper_object_m=gap)


# ---- many trials, one process per core ------------------------------------------------------------
_WORKER: dict = {}


@dataclass
class TrialSpec:
    """One cell entry: predictor ``variant`` tracking ``target`` keyframes in ``mode``, the plan's cues from
    ``cues`` (the seed's expert path, or the scene's poses: what a user without an expert has)."""

    variant: str
    target: str
    mode: str = "one-shot"
    video: bool = False
    cues: str = "expert"

    def __post_init__(self) -> None:
        if self.cues not in CUE_SOURCES:
            raise ValueError(f"cues must be one of {CUE_SOURCES}; got {self.cues!r}")


def _init_worker(task: str, image_size: int, predictors: dict[str, str], planner_dirs: tuple[str, str] | None,
                 planner_steps: int | None, expert_noise: float, sampler: tuple[str, int] | None,
                 retrieval_strength: float | None = None, device: str = "cpu",
                 demo_dataset: str | None = None) -> None:
    from sweet_pipeline.predictor.modeling_goal_diffusion import GoalPolicy
    from sweet_pipeline.sim.env import make_env
    from sweet_pipeline.tasks import get_task_spec

    torch.set_num_threads(1)
    _WORKER["sim"] = make_env(get_task_spec(task), image_size)
    _WORKER["policies"] = {v: GoalPolicy.from_pretrained(Path(d), device=device) for v, d in predictors.items()}
    if sampler:
        for p in _WORKER["policies"].values():
            p.set_sampler(*sampler)
    _WORKER["planner"] = None
    if planner_dirs:
        from sweet_pipeline.backends import load_planner

        _WORKER["planner"] = load_planner(Path(planner_dirs[0]), Path(planner_dirs[1]), device=device,
                                          num_steps=planner_steps, retrieval_strength=retrieval_strength)
    _WORKER["expert_noise"] = expert_noise
    _WORKER["demos"] = None
    if demo_dataset:  # the authors' protocol: trials start from held-out demos' first states
        from sweet_pipeline.data.lerobot_io import read_episodes

        _WORKER["demos"] = {e.meta["episode_index"]: e for e in read_episodes(Path(demo_dataset), task,
                                                                             with_images=False)}


@dataclass
class SeedPlan:
    """What every trial of one seed shares: its ground truth and its one-shot plans k_1..k_M, one per cue source.
    Made once per seed (the evaluation_plans stage), so every predictor variant, in whichever process or
    partition it runs, tracks the very same targets: the paired comparison of Table 2."""

    reference: Reference
    plans: dict[str, np.ndarray] = field(default_factory=dict)  # cue source -> (M, H, W, 3) uint8
    plan_seconds: dict[str, float] = field(default_factory=dict)


def _prepare_seed(seed: int, cue_sources: list[str]) -> SeedPlan | dict:
    """The seed's reference (the scripted expert's run, or a held-out demo) and its one-shot plan for each cue
    source; a seed whose reference lacks a phase is excluded (``{"seed", "excluded"}``), which is seeded too."""
    sim, planner, demos = _WORKER["sim"], _WORKER["planner"], _WORKER["demos"]
    initial_state = None
    try:
        if demos is not None:  # ``seed`` is a held-out demo's episode index
            reference = demo_reference(sim, demos[seed], seed)
            initial_state = demos[seed].sim_states[0]
        else:
            reference = expert_reference(sim, seed, _WORKER["expert_noise"])
    except ValueError as err:  # the expert's run lacks a phase: no ground truth for this seed
        return {"seed": seed, "excluded": f"no reference: {err}"}
    prepared = SeedPlan(reference)
    if cue_sources:
        if planner is None:
            raise ValueError(f"seed {seed}: plans with cues {cue_sources} need a planner (planner_dirs)")
        t0 = time.perf_counter()
        obs = None  # expert and language-only cues need no observation; scene cues and a demo's first frame do
        if demos is not None or "scene" in cue_sources:
            obs = warm_up(sim, seed, initial_state)
        # the first observation after warm-up; for a seed it is the expert run's frame 0 (same state), while a
        # demo's frame 0 precedes the warm-up
        first = reference.keyframes[0] if demos is None else sim.render()
        setup_seconds = time.perf_counter() - t0
        for cues in cue_sources:
            t0 = time.perf_counter()
            prepared.plans[cues] = np.stack(plan_targets(planner, first, reference, seed=0,
                                                         steps=cue_steps(sim, obs, reference, cues)))
            prepared.plan_seconds[cues] = setup_seconds + time.perf_counter() - t0
    return prepared


def _run_seed(seed: int, trials: list[TrialSpec], video_dir: str | None,
              prepared: SeedPlan | dict | None = None) -> list[dict]:
    """Every trial of one seed, sharing its expert reference and its one-shot plans (``prepared``, else made
    here)."""
    sim, demos = _WORKER["sim"], _WORKER["demos"]
    if prepared is None:
        prepared = _prepare_seed(seed, list(dict.fromkeys(t.cues for t in trials if t.target == "generated")))
    if isinstance(prepared, dict):  # excluded
        return [prepared]
    initial_state = demos[seed].sim_states[0] if demos is not None else None
    out = []
    for t in trials:
        if t.target == "generated" and t.cues not in prepared.plans:
            raise ValueError(f"seed {seed}: no one-shot plan with {t.cues} cues was prepared (have "
                             f"{sorted(prepared.plans)}) for the {t.variant} predictor's generated targets")
        tag = "" if t.cues == "expert" else f"-{t.cues}-cues"
        video = Path(video_dir) / f"{sim.spec.name}-{t.variant}-{t.target}-{t.mode}{tag}-{seed}.mp4" \
            if (t.video and video_dir) else None
        plan_ = prepared.plans.get(t.cues) if t.target == "generated" else None
        result = run_trial(sim, _WORKER["policies"][t.variant], seed, t.target, _WORKER["planner"], t.mode,
                           prepared.reference, video, plan=None if plan_ is None else list(plan_),
                           plan_seconds=prepared.plan_seconds.get(t.cues, 0.0), cues=t.cues,
                           initial_state=initial_state)
        out.append({**result.to_json(), "variant": t.variant})
    return out


def _over_seeds(init: tuple, work, args_of, seeds: list, workers: int, desc: str, log=None, progress=None) -> list:
    """``work(seed, *args_of(seed))`` for every seed, in order, in ``workers`` spawned processes (each set up by
    ``_init_worker(*init)``), or here when ``workers`` <= 1; ``progress(done, results)`` may return a log line."""
    import concurrent.futures as cf
    import multiprocessing as mp

    from tqdm import tqdm

    if workers <= 1:
        _init_worker(*init)
        return [work(s, *args_of(s)) for s in tqdm(seeds, desc=desc)]
    out: dict = {}
    with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                                initargs=init) as pool:
        futures = {pool.submit(work, s, *args_of(s)): s for s in seeds}
        for i, fut in enumerate(tqdm(cf.as_completed(futures), total=len(futures), desc=desc)):
            out[futures[fut]] = fut.result()
            if log and progress and (i + 1) % 10 == 0:
                log(progress(i + 1, list(out.values())))
    return [out[s] for s in seeds]


def prepare_plans(task: str, image_size: int, seeds: list[int], cue_sources: list[str],
                  planner_dirs: tuple[str, str] | None, workers: int = 2, expert_noise: float = 0.08,
                  planner_steps: int | None = None, device: str = "cpu", demo_dataset: Path | None = None,
                  log=None) -> dict[int, SeedPlan | dict]:
    """Each seed's :class:`SeedPlan` (reference + one-shot plan per cue source), or its exclusion, in
    ``workers`` processes; what :func:`evaluate` takes as ``prepared``."""
    for cues in cue_sources:
        if cues not in CUE_SOURCES:
            raise ValueError(f"cues must be one of {CUE_SOURCES}; got {cues!r}")
    init = (task, image_size, {}, planner_dirs, planner_steps, expert_noise, None, None, device,
            str(demo_dataset) if demo_dataset else None)
    done = _over_seeds(init, _prepare_seed, lambda s: (list(cue_sources),), seeds, workers, f"{task} plans", log,
                       lambda n, _: f"{task}: plans for {n}/{len(seeds)} seeds")
    return dict(zip(seeds, done))


SEED_PLANS_INDEX, SEED_PLANS_ARRAYS = "seed_plans.json", "seed_plans.safetensors"


def save_seed_plans(directory: Path, prepared: dict[int, SeedPlan | dict]) -> None:
    """``seed_plans.json`` (annotations, eef positions, timings, exclusions) + ``seed_plans.safetensors``
    (reference keyframes and plans, uint8) in ``directory``."""
    from safetensors.numpy import save_file

    index, arrays = [], {}
    for seed, p in sorted(prepared.items()):
        if isinstance(p, dict):
            index.append(p)
            continue
        r = p.reference
        index.append({"seed": seed, "expert_success": bool(r.expert_success), "annotation": r.annotation.to_json(),
                      "keyframe_eef": np.asarray(r.keyframe_eef, dtype=float).tolist(),
                      "plan_seconds": p.plan_seconds, "cues": sorted(p.plans)})
        arrays[f"{seed}/keyframes"] = np.ascontiguousarray(r.keyframes, dtype=np.uint8)
        for cues, frames in p.plans.items():
            arrays[f"{seed}/plan/{cues}"] = np.ascontiguousarray(frames, dtype=np.uint8)
    (Path(directory) / SEED_PLANS_INDEX).write_text(json.dumps(index, indent=1))
    save_file(arrays, str(Path(directory) / SEED_PLANS_ARRAYS))


def load_seed_plans(directory: Path) -> dict[int, SeedPlan | dict]:
    """What :func:`save_seed_plans` wrote; a missing or inconsistent entry is an InputError naming the file, the
    seed and the field."""
    from safetensors.numpy import load_file

    from sweet_pipeline.errors import InputError

    index_path, arrays_path = Path(directory) / SEED_PLANS_INDEX, Path(directory) / SEED_PLANS_ARRAYS
    for path in (index_path, arrays_path):
        if not path.exists():
            raise InputError(path, "missing: materialise evaluation_plans for this task first")
    arrays = load_file(str(arrays_path))
    out: dict[int, SeedPlan | dict] = {}
    for entry in json.loads(index_path.read_text()):
        seed = entry.get("seed")
        if "excluded" in entry:
            out[seed] = entry
            continue
        try:
            annotation = EpisodeAnnotation.from_json(entry["annotation"])
            keyframes = arrays[f"{seed}/keyframes"]
            plans = {c: arrays[f"{seed}/plan/{c}"] for c in entry["cues"]}
            eef = np.asarray(entry["keyframe_eef"], dtype=float)
            plan_seconds = {k: float(v) for k, v in entry["plan_seconds"].items()}
        except (KeyError, TypeError) as err:
            raise InputError(index_path, f"entry lacks or garbles {err}", episode=seed, field=str(err)) from err
        if len(eef) != len(keyframes):
            raise InputError(index_path, f"{len(eef)} keyframe eef positions for {len(keyframes)} keyframes",
                             episode=seed, field="keyframe_eef")
        out[seed] = SeedPlan(Reference(seed, bool(entry.get("expert_success")), annotation, keyframes, eef), plans,
                             plan_seconds)
    return out


def evaluate(task: str, image_size: int, predictors: dict[str, str], seeds: list[int],
             trials_for_seed, planner_dirs: tuple[str, str] | None = None, planner_steps: int | None = None,
             workers: int = 2, video_dir: Path | None = None, expert_noise: float = 0.08,
             sampler: tuple[str, int] | None = None, log=None,
             retrieval_strength: float | None = None, device: str = "cpu",
             demo_dataset: Path | None = None, prepared: dict[int, SeedPlan | dict] | None = None) -> list[dict]:
    """Run ``trials_for_seed(seed) -> [TrialSpec]`` for every seed in ``workers`` processes (spawned,
    one GL context and one torch thread each). Every random draw is seeded per seed (reset, expert
    noise, plan, diffusion noise), whatever the worker count; the runs are still not bit-reproducible
    (two identical runs ended the same seed's subgoal 1.9 vs 1.5 cm from the truth, docs/BENCHMARKS.md),
    so seeds near the success threshold can flip between runs. ``retrieval_strength`` overrides the one
    stored with the planner's LoRA (0 = plans sampled from pure noise). With ``demo_dataset`` the "seeds"
    are episode indices of that dataset's held-out demos, each trial starting from the demo's first state.
    ``prepared`` (from :func:`prepare_plans`) gives each seed's reference and one-shot plans; without it each
    seed makes its own (then a planner is needed for generated targets)."""
    init = (task, image_size, predictors, planner_dirs, planner_steps, expert_noise, sampler, retrieval_strength,
            device, str(demo_dataset) if demo_dataset else None)
    video = str(video_dir) if video_dir else None

    def progress(n: int, done: list[list[dict]]) -> str:
        flat = [r for rs in done for r in rs if "success" in r]
        return f"{task}: {n}/{len(seeds)} seeds, {sum(r['success'] for r in flat)}/{len(flat)} successes"

    per_seed = _over_seeds(init, _run_seed, lambda s: (trials_for_seed(s), video,
                                                       None if prepared is None else prepared[s]),
                           seeds, workers, f"{task} trials", log, progress)
    return _ordered([r for rs in per_seed for r in rs])


def _ordered(results: list[dict]) -> list[dict]:
    # one order whatever the worker count or completion order, so trials.json is reproducible
    return sorted(results, key=lambda r: (r["seed"], r.get("variant", ""), r.get("target", ""), r.get("mode", ""),
                                          r.get("cues", "expert")))


def reusable_results(previous: list[dict], seeds: list[int], trials_for_seed) -> tuple[list[dict], dict[int, list]]:
    """Split a trial plan into what ``previous`` results (of an evaluation with the same predictors, planner,
    protocol and code) already answer and what still has to run: (reused results, {seed: [TrialSpec] to
    run}). A trial is answered by a result of the same seed, variant, target, mode, video flag and cue source
    (results from before cue sources were recorded count as expert cues); a seed
    the previous evaluation excluded (its expert reference failed, which is seeded) stays excluded. So
    more trials, another seed block that overlaps this one, or a cell added to the plan run only what is
    new."""
    done, excluded = {}, {}
    for r in previous:
        if "excluded" in r:
            excluded[r["seed"]] = r
        else:
            done[(r["seed"], r["variant"], r["target"], r["mode"], r.get("video") is not None,
                  r.get("cues", "expert"))] = r
    reused, to_run = [], {}
    for seed in seeds:
        if seed in excluded:
            reused.append(excluded[seed])
            continue
        specs = trials_for_seed(seed)
        hits = [done.get((seed, t.variant, t.target, t.mode, bool(t.video), t.cues)) for t in specs]
        reused += [h for h in hits if h is not None]
        missing = [t for t, h in zip(specs, hits) if h is None]
        if missing:
            to_run[seed] = missing
    return reused, to_run


def merge_results(reused: list[dict], new: list[dict]) -> list[dict]:
    """Reused and newly run trial results in the one reproducible order of ``evaluate``."""
    return _ordered([*reused, *new])
