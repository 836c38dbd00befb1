"""``sweet``: what a user does outside the Dagster UI.

    sweet import robomimic FILE --task lift --out DIR     robomimic HDF5 -> episode dataset
    sweet annotations import-release FILE --dataset DIR --task lift --out FILE
                                                         authors' annotations -> sweet-annotations/1
    sweet plan --image frame.png --task lift [--arrow x1,y1,x2,y2] --out plan.png
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sweet_pipeline.tasks import TASK_NAMES


def _import_robomimic(args: argparse.Namespace) -> int:
    from sweet_pipeline.data.lerobot_io import write_episodes
    from sweet_pipeline.data.robomimic import import_robomimic, list_demos
    from sweet_pipeline.sim.env import make_env
    from sweet_pipeline.tasks import get_task_spec

    spec = get_task_spec(args.task)
    out = Path(args.out)
    if out.exists():
        print(f"error: {out} exists; choose a new --out directory", file=sys.stderr)
        return 2
    demos = list_demos(Path(args.file))
    if args.max_demos:
        demos = demos[: args.max_demos]
    sim = make_env(spec, args.image_size)
    tmp = out.with_name(f".{out.name}.partial")
    if tmp.exists():
        import shutil

        shutil.rmtree(tmp)
    count = write_episodes(
        import_robomimic(Path(args.file), spec, args.image_size, demos=demos, sim=sim), tmp,
        repo_id=args.repo_id or f"sweet/{spec.name}-robomimic", task_text=spec.task_text,
        extra_meta={"task": spec.name, "camera_matrix": sim.camera_matrix(args.image_size),
                    "image_size": args.image_size, "camera": "agentview", "imported_from": str(args.file)},
    )
    tmp.rename(out)  # only a finished dataset appears under --out
    print(f"wrote {count} episodes of task {spec.name} to {out}")
    return 0


def _import_release_annotations(args: argparse.Namespace) -> int:
    import numpy as np

    from sweet_pipeline.data.lerobot_io import read_episodes, read_sweet_meta
    from sweet_pipeline.keyframes.annotate import EpisodeAnnotation, build_transitions, gripper_image_points
    from sweet_pipeline.keyframes.annotation_io import load_release_annotations, save_annotations
    from sweet_pipeline.tasks import get_task_spec

    spec = get_task_spec(args.task)
    episodes = {e.meta["episode_index"]: e for e in read_episodes(Path(args.dataset), spec.name, with_images=False)}
    spans = load_release_annotations(Path(args.file), {i: len(e) for i, e in episodes.items()})
    meta = read_sweet_meta(Path(args.dataset))
    camera = np.asarray(meta["camera_matrix"])
    annotations = []
    for ep, rows in sorted(spans.items()):
        if ep not in episodes:
            print(f"error: {args.file}: episode {ep}: not in dataset {args.dataset}", file=sys.stderr)
            return 2
        episode = episodes[ep]
        keyframes = [rows[0][0]] + [end for _, end, _ in rows]
        points = gripper_image_points(episode, camera, meta["image_size"])
        transitions = build_transitions(spec, episode, keyframes, points, texts=[p for _, _, p in rows])
        annotations.append(EpisodeAnnotation(task=spec.name, episode_index=ep, seed=episode.seed,
                                             num_frames=len(episode), transitions=transitions, source=str(args.file)))
    save_annotations(Path(args.out), spec.name, annotations)
    print(f"wrote {len(annotations)} annotated episodes to {args.out}")
    return 0


def _parse_arrow(text: str, size: int) -> tuple[float, float, float, float]:
    try:
        x1, y1, x2, y2 = (float(v) for v in text.split(","))
    except ValueError as exc:
        raise ValueError(f"--arrow {text!r}: expected x1,y1,x2,y2 (pixels of the input image)") from exc
    return (x1 / size, y1 / size, x2 / size, y2 / size)


def _plan(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from sweet_pipeline.backends import load_planner
    from sweet_pipeline.keyframes.arrows import draw_cue, keyframe_strip
    from sweet_pipeline.paths import artifact_dir
    from sweet_pipeline.planner.arrow_providers import from_user_points
    from sweet_pipeline.planner.base import plan
    from sweet_pipeline.tasks import get_task_spec

    spec = get_task_spec(args.task)
    frame = cv2.imread(args.image, cv2.IMREAD_COLOR)
    if frame is None:
        print(f"error: {args.image}: not a readable image", file=sys.stderr)
        return 2
    frame = np.ascontiguousarray(frame[:, :, ::-1])
    base = Path(args.planner) if args.planner else artifact_dir("planner_base")
    lora = Path(args.lora) if args.lora else artifact_dir("planner_lora")
    if not (base / "backend.json").exists():
        print(f"error: no planner at {base}; materialise planner_base (make run) or pass --planner", file=sys.stderr)
        return 2
    planner = load_planner(base, lora if (lora / "backend.json").exists() else None, device=args.device,
                           num_steps=args.steps, retrieval_strength=args.retrieval_strength)
    size = planner.image_size
    h, w = frame.shape[:2]
    if h != w:
        print(f"error: {args.image}: the planner edits square frames, got {w}x{h}", file=sys.stderr)
        return 2
    steps = from_user_points(spec, [_parse_arrow(a, w) for a in args.arrow], args.text)
    o0 = cv2.resize(frame, (size, size), interpolation=cv2.INTER_AREA) if w != size else frame
    keyframes = plan(planner, o0, steps, seed=args.seed)
    shown = [keyframes[0] if steps[0].arrow is None else draw_cue(keyframes[0], steps[0].arrow.start_point,
                                                                    steps[0].arrow.end_point,
                                                                    steps[0].arrow.gripper_transition,
                                                                    steps[0].arrow.cue)] + keyframes[1:]
    strip = keyframe_strip(shown, ["input"] + [f"k{m}" for m in range(1, len(keyframes))], height=max(size, 128))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), strip[:, :, ::-1])
    print(f"wrote a {len(keyframes) - 1}-keyframe plan for {spec.name} to {out}")
    return 0


def _rollout(args: argparse.Namespace) -> int:
    import torch

    from sweet_pipeline.backends import load_planner
    from sweet_pipeline.evaluation.closed_loop import run_trial
    from sweet_pipeline.paths import artifact_dir
    from sweet_pipeline.predictor.modeling_goal_diffusion import GoalPolicy
    from sweet_pipeline.sim.env import make_env
    from sweet_pipeline.tasks import get_task_spec

    torch.set_num_threads(args.threads)
    spec = get_task_spec(args.task)
    predictor_dir = Path(args.predictor) if args.predictor else artifact_dir("trained_predictor",
                                                                             f"{args.task}|{args.variant}")
    policy = GoalPolicy.from_pretrained(predictor_dir, device=args.device)
    if args.sampler:
        policy.set_sampler(args.sampler, args.sampler_steps)
    planner = None
    if args.target == "generated" or args.mode == "feedback":
        base = Path(args.planner) if args.planner else artifact_dir("planner_base")
        lora = Path(args.lora) if args.lora else artifact_dir("planner_lora")
        if not (base / "backend.json").exists():
            print(f"error: no planner at {base}; materialise planner_base or pass --planner", file=sys.stderr)
            return 2
        planner = load_planner(base, lora if (lora / "backend.json").exists() else None, device=args.device,
                               retrieval_strength=args.retrieval_strength)
    sim = make_env(spec, args.image_size)
    result = run_trial(sim, policy, args.seed, args.target, planner, args.mode,
                       video=Path(args.video) if args.video else None, expert_noise=args.expert_noise,
                       cues=args.cues)
    endpoint = "n/a" if result.endpoint_mse is None else f"{1e4 * result.endpoint_mse:.2f} cm^2"
    print(f"{spec.name} seed {args.seed} ({args.target} targets, {args.mode}, predictor {predictor_dir}): "
          f"{'SUCCESS' if result.success else 'failure'} after {result.steps} steps; endpoint MSE {endpoint}; "
          f"{result.seconds:.1f} s (plan {result.plan_seconds:.2f} s)"
          + (f"; video {args.video}" if args.video else ""))
    return 0 if result.success else 1


RETRIEVAL_HELP = ("start each edit from the nearest same-prompt training keyframe of the LoRA's exemplar bank, "
                  "noised to this flow time (SDEdit); 0 = sample from pure noise; default: the strength stored "
                  "with the LoRA (the profile's planner_retrieval_strength)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sweet", description="SWEET pipeline tools (the Dagster graph runs "
                                     "with `dagster dev` or `make run`).")
    verbs = parser.add_subparsers(dest="verb", required=True)

    imp = verbs.add_parser("import", help="import demonstrations from another format")
    imp_kinds = imp.add_subparsers(dest="kind", required=True)
    rm = imp_kinds.add_parser(
        "robomimic", help="robomimic HDF5 -> sweet episode dataset (LeRobotDataset)",
        description="Replay a robomimic HDF5 file's simulator states in robosuite, render the agentview frames, "
        "derive phase labels from the gripper command and object height, and write a LeRobotDataset.",
    )
    rm.add_argument("file", help="robomimic HDF5 file (data/demo_N/{states,actions}, data.attrs['env_args'])")
    rm.add_argument("--task", required=True, choices=TASK_NAMES, help="task spec the file must match")
    rm.add_argument("--out", required=True, help="output dataset directory (must not exist)")
    rm.add_argument("--image-size", type=int, default=128, help="rendered agentview side in pixels (default 128)")
    rm.add_argument("--max-demos", type=int, default=0, help="import only the first N demos (default: all)")
    rm.add_argument("--repo-id", default=None, help="LeRobot repo id written into the metadata "
                    "(default sweet/<task>-robomimic)")
    rm.set_defaults(func=_import_robomimic)

    ann = verbs.add_parser("annotations", help="keyframe annotation files")
    ann_kinds = ann.add_subparsers(dest="kind", required=True)
    rel = ann_kinds.add_parser(
        "import-release", help="authors' release annotations -> sweet-annotations/1",
        description="Read per-transition (start frame, end frame, prompt) annotations, validate them against "
        "the episodes, add gripper classes and arrow/circle cues computed from the episode data, and write our schema.",
    )
    rel.add_argument("file", help="release-style JSON annotation file")
    rel.add_argument("--dataset", required=True, help="episode dataset the annotations refer to")
    rel.add_argument("--task", required=True, choices=TASK_NAMES, help="task of the dataset")
    rel.add_argument("--out", required=True, help="output sweet-annotations/1 JSON file "
                     "(put it at <annotations_dir>/<task>.json to use it in the pipeline)")
    rel.set_defaults(func=_import_release_annotations)

    pl = verbs.add_parser(
        "plan", help="plan keyframes for one image with the planner",
        description="Edit one camera frame, step by step, into the task's sparse keyframe plan and write the "
        "strip (input, k1, ..., kM) as a PNG. Each edit draws its cue on the previous generated keyframe.",
    )
    pl.add_argument("--image", required=True, help="square agentview frame (PNG/JPEG)")
    pl.add_argument("--task", required=True, choices=TASK_NAMES, help="task spec: subtask texts and horizon")
    pl.add_argument("--arrow", action="append", default=[], metavar="x1,y1,x2,y2",
                    help="cue for the next step, in pixels of the input image (repeat for later steps; "
                    "steps without one are planned from language only)")
    pl.add_argument("--text", action="append", default=None, metavar="TEXT",
                    help="replace the subtask text of the next step (repeat for later steps)")
    pl.add_argument("--out", required=True, help="output PNG of the keyframe strip")
    pl.add_argument("--planner", default=None, help="planner base directory (default: the latest materialised "
                    "planner_base under $SWEET_HOME)")
    pl.add_argument("--device", default="cpu", choices=["cpu", "cuda"],
                    help="where the planner runs (default cpu; flux-kontext wants cuda)")
    pl.add_argument("--lora", default=None, help="planner LoRA directory (default: latest materialised planner_lora)")
    pl.add_argument("--seed", type=int, default=0, help="sampling seed (default 0)")
    pl.add_argument("--steps", type=int, default=None, help="denoising steps per edit from pure noise (default: "
                    "the model's; retrieval-initialised edits run that fraction of them)")
    pl.add_argument("--retrieval-strength", type=float, default=None, help=RETRIEVAL_HELP)
    pl.set_defaults(func=_plan)

    ro = verbs.add_parser(
        "rollout", help="run one closed-loop trial in robosuite",
        description="Reset the task's robosuite env to the initial state of --seed, plan the keyframes once from "
        "the first frame (or take the expert's real keyframes of that seed), and track each with the "
        "goal-conditioned predictor under the task's step budgets. Prints success (the env's own check during "
        "the last subgoal) and the endpoint MSE; exit status 0 on success, 1 on failure.",
    )
    ro.add_argument("--task", required=True, choices=TASK_NAMES, help="task to run")
    ro.add_argument("--seed", type=int, required=True, help="reset seed (held-out seeds start at 900000)")
    ro.add_argument("--predictor", default=None, help="saved predictor directory (lerobot format; default: the "
                    "latest materialised trained_predictor of --task and --variant under $SWEET_HOME)")
    ro.add_argument("--variant", default="mix", choices=["real", "gen", "mix"],
                    help="which materialised predictor to use when --predictor is not given (default mix)")
    ro.add_argument("--planner", default=None, help="planner base directory (default: latest planner_base)")
    ro.add_argument("--lora", default=None, help="planner LoRA directory (default: latest planner_lora)")
    ro.add_argument("--retrieval-strength", type=float, default=None, help=RETRIEVAL_HELP)
    ro.add_argument("--target", default="generated", choices=["generated", "real"],
                    help="track the planner's keyframes (generated, default) or the expert's (real)")
    ro.add_argument("--mode", default="one-shot", choices=["one-shot", "feedback"],
                    help="plan once from the first frame (default), or replan each next keyframe from the "
                    "actual frame after every subgoal")
    ro.add_argument("--cues", default="expert", choices=["expert", "scene", "none"],
                    help="cues of the generated plan: the seed's expert path (default, the tables' protocol), "
                    "computed from the object and target poses (the user-specified mode), or none (language only)")
    ro.add_argument("--video", default=None, help="write an MP4 of the agentview camera with the target keyframe "
                    "beside it")
    ro.add_argument("--image-size", type=int, default=128, help="camera side in pixels; must be the planner's "
                    "(default 128)")
    ro.add_argument("--sampler", default=None, choices=["ddim", "ddpm"], help="override the predictor's sampler")
    ro.add_argument("--sampler-steps", type=int, default=None, help="DDIM steps when --sampler ddim")
    ro.add_argument("--expert-noise", type=float, default=0.08, help="noise of the expert run that gives the "
                    "seed's real keyframes and cues (default 0.08, as the demonstrations)")
    ro.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    ro.add_argument("--device", default="cpu", choices=["cpu", "cuda"],
                    help="where the predictor and planner run (default cpu)")
    ro.set_defaults(func=_rollout)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError, KeyError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
