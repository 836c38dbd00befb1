"""``sweet``: what a user does outside the Dagster UI.

    sweet import robomimic FILE --task lift --out DIR     robomimic HDF5 -> episode dataset
    sweet import lerobot DIR --out DIR [--preset droid-openpi]    local LeRobotDataset -> episode dataset
    sweet import mcap FILE_OR_DIR --image-topic T --gripper-topic T --out DIR    MCAP logs -> episode dataset
    sweet annotate DATASET --task lift --out FILE         annotate keyframes and arrows in a local web page
    sweet annotations import-release FILE --dataset DIR --task lift --out FILE
                                                         authors' annotations -> sweet-annotations/1
    sweet plan --image frame.png --task lift [--arrow x1,y1,x2,y2] --out plan.png
    sweet rollout --task lift --seed 900000 [--video out.mp4]
    sweet lineage success_rates.lift.mix.generated       the chain of artifacts behind a number
    sweet rebuild --stale [--dry-run]                    what is stale and why; rebuild exactly that
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sweet_pipeline.errors import InputError, reading
from sweet_pipeline.tasks import TASK_NAMES

MAX_IMAGE_SIDE = 4096  # sweet plan: larger inputs are refused from their header, before decoding
MAX_IMAGE_PIXELS = MAX_IMAGE_SIDE * MAX_IMAGE_SIDE


def bounded_int(low: int, high: int | None = None):
    """argparse type: an integer in [low, high] (high None = unbounded)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from exc
        if value < low or (high is not None and value > high):
            raise argparse.ArgumentTypeError(f"{value} is outside [{low}, {high if high is not None else 'inf'}]")
        return value
    return parse


def bounded_float(low: float, high: float):
    """argparse type: a finite number in [low, high]."""
    def parse(text: str) -> float:
        import math

        try:
            value = float(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from exc
        if not math.isfinite(value) or not low <= value <= high:
            raise argparse.ArgumentTypeError(f"{text} is not a finite number in [{low}, {high}]")
        return value
    return parse


IMAGE_SIZE = bounded_int(32, 1024)
THREADS = bounded_int(1, 256)
SEED = bounded_int(0, 2**32 - 1)


def _write_new_dataset(episodes, out: Path, repo_id: str, task_text: str, meta: dict, **writer_options) -> int:
    """Write episodes as a new dataset at ``out`` through a hidden temp folder: only a finished dataset
    appears under ``out``, and nothing partial is left behind, whatever happened."""
    import shutil

    from sweet_pipeline.data.lerobot_io import write_episodes

    tmp = out.with_name(f".{out.name}.partial")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        count = write_episodes(episodes, tmp, repo_id=repo_id, task_text=task_text, extra_meta=meta, **writer_options)
        tmp.rename(out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return count


def _import_robomimic(args: argparse.Namespace) -> int:
    from sweet_pipeline.data.robomimic import check_task, import_robomimic, list_demos
    from sweet_pipeline.sim.env import make_env
    from sweet_pipeline.tasks import get_task_spec

    spec = get_task_spec(args.task)
    source, out = Path(args.file), Path(args.out)
    if out.exists():
        raise InputError(out, "exists; choose a new --out directory", field="--out")
    if not source.is_file():
        raise InputError(source, "no such file (a robomimic HDF5 file)")
    with reading(source, "robomimic HDF5 file"):
        demos = list_demos(source)
        check_task(source, spec)
    if args.max_demos:
        demos = demos[: args.max_demos]
    sim = make_env(spec, args.image_size)
    with reading(source, "robomimic HDF5 file"):
        count = _write_new_dataset(
            import_robomimic(source, spec, args.image_size, demos=demos, sim=sim), out,
            repo_id=args.repo_id or f"sweet/{spec.name}-robomimic", task_text=spec.task_text,
            meta={"task": spec.name, "camera_matrix": sim.camera_matrix(args.image_size),
                  "image_size": args.image_size, "camera": "agentview", "imported_from": str(source)})
    print(f"wrote {count} episodes of task {spec.name} to {out}")
    return 0


def _camera_matrix(path: str | None) -> list | None:
    """A (3, 4) world -> pixel matrix (at the imported image size) from a JSON file, for projected arrows."""
    from sweet_pipeline.data.sources import read_camera_matrix

    return None if path is None else read_camera_matrix(path, "--camera-matrix")


def _write_recorded(episodes, out: Path, repo_id: str, meta: dict, fps: int) -> int:
    return _write_new_dataset(episodes, out, repo_id, meta.get("task_text") or "", meta, fps=fps,
                              robot_type="unknown")


def _recorded_meta(args: argparse.Namespace, source: Path, source_kind: str) -> dict:
    from sweet_pipeline.tasks import get_task_spec

    spec = get_task_spec(args.task) if args.task else None
    return {"task": args.task or "recorded", "task_text": spec.task_text if spec else None,
            "camera_matrix": _camera_matrix(args.camera_matrix), "image_size": args.image_size,
            "camera": None, "imported_from": str(source), "source_kind": source_kind}


def _import_lerobot(args: argparse.Namespace) -> int:
    from itertools import islice

    from sweet_pipeline.data.lerobot_source import keys_from_options, read_lerobot

    source, out = Path(args.dir), Path(args.out)
    if out.exists():
        raise InputError(out, "exists; choose a new --out directory", field="--out")
    try:
        keys = keys_from_options(args.preset, {
            "image_key": args.image_key, "state_keys": args.state_keys, "gripper_key": args.gripper_key,
            "action_keys": args.action_keys, "eef_pose_key": args.eef_pose_key,
            "eef_pose_format": args.eef_pose_format, "gripper_open": args.gripper_open,
            "gripper_closed": args.gripper_closed, "scene_key": args.scene_key})
    except ValueError as exc:
        raise InputError(source, str(exc), field="--gripper-open / --gripper-closed") from exc
    summary, episodes = read_lerobot(source, keys, args.image_size, task=args.task or "recorded")
    if args.max_episodes:
        episodes = islice(episodes, args.max_episodes)
    meta = _recorded_meta(args, source, "lerobot") | {"camera": summary.keys["image"], "keys": summary.keys,
                                                      "source_fps": summary.fps, "preset": args.preset}
    count = _write_recorded(episodes, out, args.repo_id or f"sweet/{source.name}", meta, summary.fps)
    print(f"wrote {count} recorded episodes ({summary.frames} frames in the source) from {source} to {out}")
    return 0


def _import_mcap(args: argparse.Namespace) -> int:
    from sweet_pipeline.data.mcap_source import mcap_files, read_mcap, topics_from_options

    source, out = Path(args.path), Path(args.out)
    if out.exists():
        raise InputError(out, "exists; choose a new --out directory", field="--out")
    try:
        topics = topics_from_options({
            "image_topic": args.image_topic, "state_topic": args.state_topic, "gripper_topic": args.gripper_topic,
            "joint_topic": args.joint_topic, "action_topic": args.action_topic, "pose_field": args.pose_field,
            "gripper_field": args.gripper_field, "gripper_open": args.gripper_open,
            "gripper_closed": args.gripper_closed, "tolerance_s": args.tolerance})
    except ValueError as exc:
        raise InputError(source, str(exc), field="--gripper-topic / --tolerance") from exc
    files = mcap_files(source)
    dropped: dict[str, int] = {}
    fps: list[float] = []

    def episodes():
        for episode, stats in read_mcap(source, topics, args.image_size, task=args.task or "recorded"):
            for role, n in stats.dropped_no_state.items():
                dropped[role] = dropped.get(role, 0) + n
            fps.append(episode.meta["fps"])
            if args.scene:
                episode.meta["scene"] = args.scene
            yield episode

    meta = _recorded_meta(args, source, "mcap") | {"camera": args.image_topic, "topics": {
        "image": args.image_topic, "pose": args.state_topic, "gripper": args.gripper_topic,
        "joints": args.joint_topic, "action": args.action_topic}, "tolerance_s": args.tolerance,
        "source_fps": args.fps}
    count = _write_recorded(episodes(), out, args.repo_id or f"sweet/{source.stem}", meta, args.fps)
    if dropped:
        print(f"note: dropped frames without a state message within {args.tolerance} s: "
              + ", ".join(f"{k} {v}" for k, v in dropped.items()), file=sys.stderr)
    print(f"wrote {count} recorded episodes from {len(files)} MCAP file(s) to {out}")
    return 0


def _annotate(args: argparse.Namespace) -> int:
    from sweet_pipeline.keyframes.annotation_app import AnnotationSession, serve
    from sweet_pipeline.tasks import get_task_spec

    out = Path(args.out)
    if out.is_dir():
        raise InputError(out, "is a directory; --out names the annotation file to write", field="--out")
    session = AnnotationSession(Path(args.dataset), get_task_spec(args.task), out)
    print(f"annotating {len(session.episodes)} episodes of {args.dataset} ({len(session.saved)} already in {out}): "
          f"open http://{args.host}:{args.port}/ ; Ctrl-C to stop")
    serve(session, args.host, args.port)
    return 0


def _import_release_annotations(args: argparse.Namespace) -> int:
    import numpy as np

    from sweet_pipeline.data.lerobot_io import camera_matrix_of, read_episodes, read_sweet_meta
    from sweet_pipeline.keyframes.annotate import EpisodeAnnotation, build_transitions, gripper_image_points
    from sweet_pipeline.keyframes.annotation_io import (
        AnnotationError,
        load_release_annotations,
        load_release_layout,
        save_annotations,
    )
    from sweet_pipeline.tasks import get_task_spec

    spec = get_task_spec(args.task)
    dataset, out, source = Path(args.dataset), Path(args.out), Path(args.file)
    if out.is_dir():
        raise InputError(out, "is a directory; --out names the annotation file to write", field="--out")
    with reading(dataset, "episode dataset"):
        meta = read_sweet_meta(dataset)
    if meta.get("task") not in (spec.name, "recorded"):
        raise InputError(dataset, f"dataset of task {meta.get('task')!r}, but --task {spec.name!r}: its prompts "
                         "would not describe its frames", field="meta/sweet.json task")
    with reading(dataset, "episode dataset"):
        episodes = {e.meta["episode_index"]: e for e in read_episodes(dataset, spec.name, with_images=False)}
    lengths = {i: len(e) for i, e in episodes.items()}
    if args.meta_dir:  # the release layout: prompt list + one meta file per step, arrow points where given
        spans = load_release_layout(source, Path(args.meta_dir), lengths)
    else:
        spans = {ep: [(*row, None, None) for row in rows]
                 for ep, rows in load_release_annotations(source, lengths).items()}
    camera = camera_matrix_of(meta)
    size = float(args.arrow_image_size or meta["image_size"])
    annotations = []
    for ep, rows in sorted(spans.items()):
        if ep not in episodes:
            raise AnnotationError(source, ep, "episode", f"not in dataset {dataset}")
        if len(rows) != spec.editing_horizon:
            raise AnnotationError(source, ep, "transitions", f"{len(rows)} transitions; task {spec.name!r} has "
                                  f"{spec.editing_horizon} subtasks ({', '.join(k.text for k in spec.keyframes)})")
        episode = episodes[ep]
        keyframes = [rows[0][0]] + [row[1] for row in rows]  # the chain (the readers checked it)
        if all(row[3] is not None and row[4] is not None for row in rows):  # the annotator's own arrows
            points = np.zeros((len(episode), 2))
            points[keyframes[0]] = np.asarray(rows[0][3]) / size
            for row in rows:
                points[row[1]] = np.asarray(row[4]) / size
            if (points[keyframes] > 1).any():
                raise AnnotationError(source, ep, "A.point / B.point", f"arrow points outside a {size:.0f} px image "
                                      "(give --arrow-image-size: the side of the frames the annotator saw)")
        elif camera is not None and episode.eef_pos is not None:  # the projected gripper track
            points = gripper_image_points(episode, camera, meta["image_size"])
        else:
            raise AnnotationError(source, ep, "A.point / B.point", "no arrow end points in the file, and the "
                                  "dataset has no camera calibration and end-effector pose to project them from")
        transitions = build_transitions(spec, episode, keyframes, points, texts=[row[2] for row in rows])
        annotations.append(EpisodeAnnotation(task=spec.name, episode_index=ep, seed=episode.seed,
                                             num_frames=len(episode), transitions=transitions, source=str(source)))
    previous = _describe_existing_annotations(out)
    save_annotations(out, spec.name, annotations)
    if previous:
        print(f"note: replaced {out} ({previous}) with {len(annotations)} annotated episodes", file=sys.stderr)
    print(f"wrote {len(annotations)} annotated episodes to {out}")
    return 0


def _describe_existing_annotations(path: Path) -> str | None:
    """What an existing output file held, so that replacing it is said out loud."""
    if not path.exists():
        return None
    try:
        import json

        return f"{len(json.loads(path.read_text()).get('episodes', []))} annotated episodes before"
    except (OSError, ValueError, AttributeError):
        return "a file that was not a readable annotation file"


def _parse_arrow(text: str, size: int) -> tuple[float, float, float, float]:
    import math

    try:
        values = [float(v) for v in text.split(",")]
    except ValueError as exc:
        raise InputError("--arrow", f"{text!r}: expected x1,y1,x2,y2 (pixels of the input image)") from exc
    if len(values) != 4:
        raise InputError("--arrow", f"{text!r}: expected 4 numbers x1,y1,x2,y2, got {len(values)}")
    if not all(math.isfinite(v) and 0 <= v <= size for v in values):
        raise InputError("--arrow", f"{text!r}: every coordinate must be a finite pixel position inside the "
                         f"{size} x {size} image")
    x1, y1, x2, y2 = values
    return (x1 / size, y1 / size, x2 / size, y2 / size)


def _image_header(path: Path) -> tuple[int, int]:
    """(width, height) from the file header, without decoding the pixels."""
    from PIL import Image

    if not path.is_file():
        raise InputError(path, "no such image file", field="--image")
    with reading(path, "image (PNG/JPEG)", field="--image"):
        with Image.open(path) as img:
            return img.size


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
    image = Path(args.image)
    # everything that can be checked is checked before the image is decoded or a model is loaded
    w, h = _image_header(image)
    if w * h > MAX_IMAGE_PIXELS or max(w, h) > MAX_IMAGE_SIDE:
        raise InputError(image, f"{w} x {h} pixels; at most {MAX_IMAGE_SIDE} x {MAX_IMAGE_SIDE} (the planner works "
                         "at a few hundred pixels)", field="--image")
    if h != w:
        raise InputError(image, f"the planner edits square frames, got {w} x {h}", field="--image")
    arrows = [_parse_arrow(a, w) for a in args.arrow]
    if args.text and any(not t.strip() for t in args.text):
        raise InputError("--text", f"{args.text}: every subtask text must be non-empty")
    if len(args.gripper) > len(arrows):
        raise InputError("--gripper", f"{len(args.gripper)} gripper states for {len(arrows)} arrows: each colours "
                         "the arrow of the same step")
    try:
        steps = from_user_points(spec, arrows, args.text, args.gripper)
    except ValueError as err:
        raise InputError("--arrow", str(err)) from err
    base = Path(args.planner) if args.planner else artifact_dir("planner_base")
    lora = Path(args.lora) if args.lora else artifact_dir("planner_lora")
    if not (base / "backend.json").exists():
        raise InputError(base, "no planner here; materialise planner_base (make run) or pass --planner",
                         field="--planner")
    with reading(image, "image (PNG/JPEG)", field="--image"):
        frame = cv2.imread(str(image), cv2.IMREAD_COLOR)
    if frame is None:
        raise InputError(image, "not a readable image (PNG/JPEG)", field="--image")
    frame = np.ascontiguousarray(frame[:, :, ::-1])
    with reading(base, "planner directory", field="--planner"):
        planner = load_planner(base, lora if (lora / "backend.json").exists() else None, device=args.device,
                               num_steps=args.steps, retrieval_strength=args.retrieval_strength)
    planner = _with_kept_gripper(_with_cue_retrieval(planner, args.cue_retrieval_px, lora), args.keep_gripper_px, lora,
                                 args.keep_window_on)
    size = planner.image_size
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
    if args.keyframes:
        directory = Path(args.keyframes)
        directory.mkdir(parents=True, exist_ok=True)
        for m, keyframe in enumerate(keyframes[1:], start=1):
            cv2.imwrite(str(directory / f"k{m}.png"), keyframe[:, :, ::-1])
    print(f"wrote a {len(keyframes) - 1}-keyframe plan for {spec.name} to {out}"
          + (f" and its keyframes to {args.keyframes}/k1.png..." if args.keyframes else ""))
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
    if not (predictor_dir / "config.json").is_file():
        raise InputError(predictor_dir, "not a saved predictor (no config.json); materialise trained_predictor or "
                         "pass --predictor", field="--predictor")
    with reading(predictor_dir, "saved predictor directory (lerobot format)", field="--predictor"):
        policy = GoalPolicy.from_pretrained(predictor_dir, device=args.device)
    if args.sampler:
        policy.set_sampler(args.sampler, args.sampler_steps)
    planner = None
    if args.target == "generated" or args.mode == "feedback":
        base = Path(args.planner) if args.planner else artifact_dir("planner_base")
        lora = Path(args.lora) if args.lora else artifact_dir("planner_lora")
        if not (base / "backend.json").exists():
            raise InputError(base, "no planner here; materialise planner_base or pass --planner", field="--planner")
        with reading(base, "planner directory", field="--planner"):
            planner = load_planner(base, lora if (lora / "backend.json").exists() else None, device=args.device,
                                   retrieval_strength=args.retrieval_strength)
        planner = _with_kept_gripper(_with_cue_retrieval(planner, args.cue_retrieval_px, lora), args.keep_gripper_px,
                                     lora, args.keep_window_on)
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


def _lineage(args: argparse.Namespace) -> int:
    from sweet_pipeline.lineage import find_row, format_tree, lineage_tree, load_report

    report, path = load_report(args.report, args.home)
    row = find_row(report, args.field, path)
    values = ", ".join(f"{k}={v}" for k, v in row.items() if k != "source" and not isinstance(v, dict | list))
    print(f"{args.field} in {path} (report run {report.get('run_id')}, profile {report.get('profile')}):")
    print(f"  {values}")
    print("computed from:")
    sources = row["source"] if isinstance(row["source"], list) else [row["source"]]
    shown: set[str] = set()
    for source in sources:  # a Table 2 cell merges its seed blocks: one chain each, shared links named "(above)"
        for line in format_tree(lineage_tree(report, source, args.home, variant=row.get("variant")), shown):
            print(f"  {line}")
    return 0


def _rebuild(args: argparse.Namespace) -> int:
    # the one verb that needs the asset graph (Dagster's stale-status resolver); imported only here
    from assets.stale import main as stale_main

    if not args.stale:
        raise InputError("sweet rebuild", "name what to rebuild: --stale (the only selection today)")
    return stale_main([] if args.dry_run else ["--materialize"])


def _with_cue_retrieval(planner, pixels: float | None, lora: Path):
    """``planner`` with cue-aware retrieval at ``pixels`` (at its own side), or unchanged when not asked."""
    if pixels is None:
        return planner
    if not hasattr(planner, "with_cue_retrieval"):
        raise InputError(lora, f"the {planner.name} planner has no retrieval, so no cue-aware retrieval",
                         field="--cue-retrieval-px")
    try:
        return planner.with_cue_retrieval(pixels / planner.image_size)
    except ValueError as err:
        raise InputError(lora, str(err), field="--cue-retrieval-px") from None


def _with_kept_gripper(planner, side_px: float | None, lora: Path, on: str | None = None):
    """``planner`` keeping the retrieved keyframe in a ``side_px`` window centred ``on`` the cue's end or the
    retrieved exemplar's gripper, or unchanged when neither is asked (each left None keeps the LoRA's own)."""
    if side_px is None and on is None:
        return planner
    field = "--keep-gripper-px" if side_px is not None else "--keep-window-on"
    if not hasattr(planner, "with_kept_gripper"):
        raise InputError(lora, f"the {planner.name} planner has no retrieval, so no retrieved gripper to keep",
                         field=field)
    side_px = planner.keep_retrieved_gripper_px if side_px is None else side_px
    if side_px and getattr(planner, "exemplars", None) is None:
        raise InputError(lora, "this LoRA has no exemplar bank, so there is no retrieved keyframe to keep",
                         field=field)
    return planner.with_kept_gripper(side_px, on)


KEEP_GRIPPER_HELP = ("side in pixels, at the planner's side, of the square around each arrow's end where the plan "
                     "keeps the retrieved training keyframe (its gripper shows the arrow colour's state; the edit "
                     "tends to put the fingers back), feathered over its outer quarter; 0 = the edit everywhere; "
                     "default: the side stored with the LoRA (the profile's planner_keep_gripper_px)")

KEEP_WINDOW_ON_HELP = ("where that square is centred: 'cue' (the arrow's end) or 'retrieved' (the retrieved "
                       "exemplar's own gripper end, a few pixels from the arrow's end where the bank has no exemplar "
                       "exactly there); default: the centre stored with the LoRA (the profile's "
                       "planner_keep_window_on)")


CUE_RETRIEVAL_HELP = ("cue-aware retrieval radius in pixels at the planner's side: only exemplars whose gripper "
                      "ends within this of the closest one to the arrow's end compete, so the plan goes where the "
                      "arrow points; 0 = retrieval by the frame only; default: the radius stored with the LoRA "
                      "(the profile's planner_cue_retrieval_px)")


RETRIEVAL_HELP = ("start each edit from the nearest same-prompt training keyframe of the LoRA's exemplar bank, "
                  "noised to this flow time (SDEdit); 0 = sample from pure noise; default: the strength stored "
                  "with the LoRA (the profile's planner_retrieval_strength)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sweet", description="SWEET pipeline tools (the Dagster graph runs "
                                     "with `dagster dev` or `make run`).")
    parser.add_argument("--debug", action="store_true", help="show the Python traceback of an error instead of "
                        "the one-line message")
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
    rm.add_argument("--image-size", type=IMAGE_SIZE, default=128,
                    help="rendered agentview side in pixels, 32-1024 (default 128)")
    rm.add_argument("--max-demos", type=bounded_int(0), default=0,
                    help="import only the first N demos (default 0: all)")
    rm.add_argument("--repo-id", default=None, help="LeRobot repo id written into the metadata "
                    "(default sweet/<task>-robomimic)")
    rm.set_defaults(func=_import_robomimic)

    def recorded_options(p: argparse.ArgumentParser) -> None:
        p.add_argument("--out", required=True, help="output dataset directory (must not exist)")
        p.add_argument("--task", default=None, choices=TASK_NAMES, help="task spec the recording performs (its "
                       "subtask texts and keyframe count); default: none, texts come from annotation files")
        p.add_argument("--image-size", type=IMAGE_SIZE, default=128,
                       help="side of the stored square frames, 32-1024 (centre crop, then resize; default 128)")
        p.add_argument("--camera-matrix", default=None, help="JSON 3 x 4 world -> pixel matrix at --image-size; "
                       "with it, arrows come from the projected gripper track")
        p.add_argument("--gripper-open", type=float, default=None, help="recorded gripper value when open "
                       "(mapped to -1)")
        p.add_argument("--gripper-closed", type=float, default=None, help="recorded gripper value when closed "
                       "(mapped to +1)")
        p.add_argument("--repo-id", default=None, help="LeRobot repo id written into the metadata")

    lr = imp_kinds.add_parser(
        "lerobot", help="local LeRobotDataset directory (e.g. DROID) -> sweet episode dataset",
        description="Read a local LeRobotDataset (v3.0) with lerobot's loader, never downloading: every file "
        "its metadata names must be present. Column names come from a preset, each overridable.",
    )
    lr.add_argument("dir", help="LeRobotDataset directory (meta/info.json, data/, videos/)")
    lr.add_argument("--preset", choices=["droid-lerobot", "droid-openpi"], default="droid-lerobot",
                    help="column naming: lerobot's DROID port (observation.images.exterior_1_left, "
                    "observation.state.cartesian_position, ...) or openpi's (exterior_image_1_left, "
                    "joint_position, gripper_position, actions); default droid-lerobot")
    lr.add_argument("--image-key", default=None, help="camera column the planner edits (overrides the preset)")
    lr.add_argument("--state-keys", nargs="+", default=None, help="proprioception columns, concatenated")
    lr.add_argument("--gripper-key", default=None, help="gripper position column")
    lr.add_argument("--action-keys", nargs="+", default=None, help="action columns or patterns (action.*)")
    lr.add_argument("--eef-pose-key", default=None, help="end-effector pose column (xyz + orientation)")
    lr.add_argument("--eef-pose-format", choices=["xyz_rpy", "xyz_quat"], default=None,
                    help="layout of the pose column (default: the preset's, xyz_rpy)")
    lr.add_argument("--scene-key", default=None, help="column holding a scene id (for seen/unseen splits)")
    lr.add_argument("--max-episodes", type=bounded_int(0), default=0,
                    help="import only the first N episodes (default 0: all)")
    recorded_options(lr)
    lr.set_defaults(func=_import_lerobot)

    mc = imp_kinds.add_parser(
        "mcap", help="MCAP logs (one file per episode) -> sweet episode dataset",
        description="Read MCAP logs with CRCs validated: images (foxglove CompressedImage, JSON or protobuf, or "
        "ROS 2 sensor_msgs/CompressedImage) aligned to the latest state message at or before each frame within "
        "--tolerance; frames without one are dropped and counted; a damaged file is refused whole.",
    )
    mc.add_argument("path", help="an .mcap file or a folder of them")
    mc.add_argument("--image-topic", required=True, help="camera topic (CompressedImage)")
    mc.add_argument("--state-topic", default=None, help="end-effector pose topic (PoseInFrame / PoseStamped / "
                    "JSON with pose.position and pose.orientation)")
    mc.add_argument("--gripper-topic", required=True, help="gripper topic (a number at --gripper-field)")
    mc.add_argument("--joint-topic", default=None, help="joint state topic (position list), added to the state")
    mc.add_argument("--action-topic", default=None, help="action topic (numbers at field 'data'); default: "
                    "actions derived from the pose (displacement to the next frame) and the gripper")
    mc.add_argument("--pose-field", default="pose", help="path to the pose inside a state message (default pose)")
    mc.add_argument("--gripper-field", default="position[0]",
                    help="path to the gripper number inside its message (default position[0]; Float64: data)")
    mc.add_argument("--tolerance", type=bounded_float(1e-4, 10.0), default=0.05,
                    help="seconds a state message may precede a frame (default 0.05)")
    mc.add_argument("--fps", type=bounded_int(1, 1000), default=15, help="frame rate written into the dataset "
                    "(default 15; the measured rate is kept per episode)")
    mc.add_argument("--scene", default=None, help="scene id given to every episode of this import")
    recorded_options(mc)
    mc.set_defaults(func=_import_mcap)

    an = verbs.add_parser(
        "annotate", help="annotate episodes by hand in a local web page",
        description="Serve a page on loopback that shows an episode's frames; set each keyframe, edit the subtask "
        "texts and click the gripper at each keyframe (the arrow's end points); Save writes the file "
        "(sweet-annotations/1) atomically. Proposed keyframes are filled in where the gripper signal allows.",
    )
    an.add_argument("dataset", help="episode dataset (a raw_episodes dataset or a `sweet import` output)")
    an.add_argument("--task", required=True, choices=TASK_NAMES, help="task spec: subtask count and default texts")
    an.add_argument("--out", required=True, help="annotation file to write (an existing one is continued)")
    an.add_argument("--host", default="127.0.0.1", help="interface to serve on (default loopback)")
    an.add_argument("--port", type=bounded_int(1, 65535), default=8765, help="port (default 8765)")
    an.set_defaults(func=_annotate)

    ann = verbs.add_parser("annotations", help="keyframe annotation files")
    ann_kinds = ann.add_subparsers(dest="kind", required=True)
    rel = ann_kinds.add_parser(
        "import-release", help="authors' release annotations -> sweet-annotations/1",
        description="Read per-transition (start frame, end frame, prompt) annotations, validate them against "
        "the episodes, add gripper classes and arrow/circle cues computed from the episode data, and write our schema.",
    )
    rel.add_argument("file", help="release-style JSON annotation file, or with --meta-dir the release layout's "
                     "prompt list (step_name, task, demo_name, step_idx, prompt)")
    rel.add_argument("--meta-dir", default=None, help="folder of per-step meta files <step_name>.json (video_id, "
                     "step_name, A.frame_index, B.frame_index, arrow points in pixels where given)")
    rel.add_argument("--arrow-image-size", type=IMAGE_SIZE, default=None, help="side of the frames the "
                     "annotator's pixel points refer to (default: the dataset's image size)")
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
    pl.add_argument("--gripper", action="append", default=[], choices=["open", "closed"],
                    help="the gripper state at the end of the next step's arrow, i.e. the arrow's colour (repeat "
                    "for later steps; default the task's own transition, e.g. a grasp ends closed)")
    pl.add_argument("--text", action="append", default=None, metavar="TEXT",
                    help="replace the subtask text of the next step (repeat for later steps)")
    pl.add_argument("--out", required=True, help="output PNG of the keyframe strip")
    pl.add_argument("--keyframes", default=None, metavar="DIR", help="also write each planned keyframe at the "
                    "planner's side as DIR/k1.png, k2.png, ... (e.g. as goals for `sweet rollout`)")
    pl.add_argument("--planner", default=None, help="planner base directory (default: the latest materialised "
                    "planner_base under $SWEET_HOME)")
    pl.add_argument("--device", default="cpu", choices=["cpu", "cuda"],
                    help="where the planner runs (default cpu; flux-kontext wants cuda)")
    pl.add_argument("--lora", default=None, help="planner LoRA directory (default: latest materialised planner_lora)")
    pl.add_argument("--seed", type=SEED, default=0, help="sampling seed (default 0)")
    pl.add_argument("--steps", type=bounded_int(1, 1000), default=None,
                    help="denoising steps per edit from pure noise, 1-1000 (default: "
                    "the model's; retrieval-initialised edits run that fraction of them)")
    pl.add_argument("--retrieval-strength", type=bounded_float(0.0, 1.0), default=None, help=RETRIEVAL_HELP)
    pl.add_argument("--cue-retrieval-px", type=bounded_float(0.0, 2048.0), default=None, help=CUE_RETRIEVAL_HELP)
    pl.add_argument("--keep-gripper-px", type=bounded_float(0.0, 2048.0), default=None, help=KEEP_GRIPPER_HELP)
    pl.add_argument("--keep-window-on", choices=["cue", "retrieved"], default=None, help=KEEP_WINDOW_ON_HELP)
    pl.set_defaults(func=_plan)

    ro = verbs.add_parser(
        "rollout", help="run one closed-loop trial in robosuite",
        description="Reset the task's robosuite env to the initial state of --seed, plan the keyframes once from "
        "the first frame (or take the expert's real keyframes of that seed), and track each with the "
        "goal-conditioned predictor under the task's step budgets. Prints success (the env's own check during "
        "the last subgoal) and the endpoint MSE; exit status 0 on success, 1 on failure.",
    )
    ro.add_argument("--task", required=True, choices=TASK_NAMES, help="task to run")
    ro.add_argument("--seed", type=SEED, required=True, help="reset seed (held-out seeds start at 900000)")
    ro.add_argument("--predictor", default=None, help="saved predictor directory (lerobot format; default: the "
                    "latest materialised trained_predictor of --task and --variant under $SWEET_HOME)")
    ro.add_argument("--variant", default="mix", choices=["real", "gen", "mix"],
                    help="which materialised predictor to use when --predictor is not given (default mix)")
    ro.add_argument("--planner", default=None, help="planner base directory (default: latest planner_base)")
    ro.add_argument("--lora", default=None, help="planner LoRA directory (default: latest planner_lora)")
    ro.add_argument("--retrieval-strength", type=bounded_float(0.0, 1.0), default=None, help=RETRIEVAL_HELP)
    ro.add_argument("--cue-retrieval-px", type=bounded_float(0.0, 2048.0), default=None, help=CUE_RETRIEVAL_HELP)
    ro.add_argument("--keep-gripper-px", type=bounded_float(0.0, 2048.0), default=None, help=KEEP_GRIPPER_HELP)
    ro.add_argument("--keep-window-on", choices=["cue", "retrieved"], default=None, help=KEEP_WINDOW_ON_HELP)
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
    ro.add_argument("--image-size", type=IMAGE_SIZE, default=128, help="camera side in pixels; must be the planner's "
                    "(default 128)")
    ro.add_argument("--sampler", default=None, choices=["ddim", "ddpm"], help="override the predictor's sampler")
    ro.add_argument("--sampler-steps", type=bounded_int(1, 1000), default=None, help="DDIM steps when --sampler ddim")
    ro.add_argument("--expert-noise", type=bounded_float(0.0, 1.0), default=0.08,
                    help="noise of the expert run that gives the "
                    "seed's real keyframes and cues (default 0.08, as the demonstrations)")
    ro.add_argument("--threads", type=THREADS, default=2, help="torch CPU threads, 1-256 (default 2)")
    ro.add_argument("--device", default="cpu", choices=["cpu", "cuda"],
                    help="where the predictor and planner run (default cpu)")
    ro.set_defaults(func=_rollout)

    li = verbs.add_parser(
        "lineage", help="the chain of artifacts behind a number of the report",
        description="Print the chain behind one number of a report: the artifact holding it, then every input "
        "down to the episodes, each with its data version, code version (+cfg-<hash> of the settings it read), "
        "Dagster run id, creation time and artifact path; an artifact the store has since replaced is flagged.")
    li.add_argument("field", help="<section>.<value>...: e.g. success_rates.lift.mix.generated, "
                    "keyframe_metrics.can.kontext-tiny+arrow, latency.wan-tiny.lift")
    li.add_argument("--report", default=None, help="report.json or its directory (default: "
                    "$SWEET_HOME/reports/latest)")
    li.add_argument("--home", default=None, help="SWEET_HOME whose store the chain is read from (default "
                    "$SWEET_HOME or .sweet)")
    li.set_defaults(func=_lineage)

    rb = verbs.add_parser(
        "rebuild", help="rebuild what is stale (the terminal's 'Materialize unsynced')",
        description="List every stale asset partition and why (code version, configuration hash, an input's new "
        "data version, or a stale upstream), then re-materialise exactly those and their downstream, in "
        "dependency order, on $DAGSTER_HOME's instance (the one `dagster dev` and `make run` use).")
    rb.add_argument("--stale", action="store_true", help="select the stale partitions (required)")
    rb.add_argument("--dry-run", action="store_true", help="only list what is stale and why")
    rb.set_defaults(func=_rebuild)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (InputError, ValueError, FileNotFoundError, KeyError, OSError) as exc:
        if args.debug:
            raise
        message = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
