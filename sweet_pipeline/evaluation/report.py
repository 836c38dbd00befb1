"""The evaluation report: one self-contained HTML page (every picture inlined) and a JSON file with
the same numbers. The JSON layout is the contract (``REPORT_SCHEMA``); the HTML is built from it plus
the pictures, so the page never shows a number the JSON lacks.

No Dagster here: the asset gathers the inputs (rows, pictures, lineage) and calls ``write_report``.
"""

from __future__ import annotations

import base64
import html
import io
import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sweet_pipeline.evaluation.replay_baseline import REPLAY_MODE

REPORT_SCHEMA = "sweet-report/1"

# The paper's figures (../shared/REFERENCE.md), shown beside ours for reference only.
PAPER_TABLE1 = [
    {"dataset": "RoboMimic", "method": "Wan2.2 TI2V 5B", "mse": 0.01777, "psnr": 19.00, "ssim": 0.8563,
     "lpips": 0.1303},
    {"dataset": "RoboMimic", "method": "FLUX-Kontext", "mse": 0.01114, "psnr": 20.71, "ssim": 0.9119,
     "lpips": 0.07832},
]
PAPER_TABLE2 = {  # success %, (task, target) -> {Real, Gen, Mix}
    ("lift", "generated"): (58.0, 91.5, 92.0), ("lift", "real"): (87.0, 78.5, 92.0),
    ("can", "generated"): (45.0, 66.0, 81.0), ("can", "real"): (67.0, 34.0, 79.0),
    ("square", "generated"): (4.5, 13.5, 29.5), ("square", "real"): (14.0, 10.5, 31.5),
}
PAPER_LATENCY = "about 10 s per 3-keyframe plan (FLUX-Kontext) vs over 400 s per 81-frame Wan2.2 rollout, one H20"


@dataclass
class Figure:
    """A picture for the page: PNG, or an animated WebP for a rollout."""

    title: str
    data: bytes
    mime: str = "image/png"
    caption: str = ""
    section: str = "pictures"


@dataclass
class ReportContent:
    run_id: str
    profile: str
    created: str
    keyframe_metrics: list[dict]
    success_rates: list[dict]
    latency: list[dict]
    filter_stats: list[dict]
    lineage: dict[str, dict]
    cost: list[dict] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    controllability: list[dict] = field(default_factory=list)  # one row per task (evaluation.cue_control)

    def to_json(self) -> dict:
        return {"schema": REPORT_SCHEMA, "run_id": self.run_id, "profile": self.profile, "created": self.created,
                "keyframe_metrics": self.keyframe_metrics, "scene_drops": scene_drops(self.keyframe_metrics),
                "success_rates": self.success_rates, "latency": self.latency, "cost": self.cost,
                "filter_stats": self.filter_stats, "controllability": self.controllability,
                "lineage": self.lineage, "notes": self.notes,
                "paper": {"table1": PAPER_TABLE1, "latency": PAPER_LATENCY,
                          "table2": [{"task": t, "target": g, "real": r[0], "gen": r[1], "mix": r[2]}
                                     for (t, g), r in PAPER_TABLE2.items()]}}


# --- pictures ------------------------------------------------------------------------------------------
def png_bytes(image_rgb: np.ndarray) -> bytes:
    import cv2

    ok, png = cv2.imencode(".png", np.ascontiguousarray(np.asarray(image_rgb)[:, :, ::-1]))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return png.tobytes()


def video_to_webp(path: Path, max_frames: int = 48, fps: float = 10.0) -> bytes:
    """An MP4 (any codec OpenCV reads) as an animated WebP, which every browser shows inline; the
    trials' MP4s use mp4v, which browsers do not play."""
    import cv2
    from PIL import Image

    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame[:, :, ::-1])
    cap.release()
    if not frames:
        raise ValueError(f"{path}: no frames could be read")
    picks = np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).round().astype(int)
    images = [Image.fromarray(np.ascontiguousarray(frames[i])) for i in picks]
    buf = io.BytesIO()
    images[0].save(buf, format="WEBP", save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0,
                   quality=80)
    return buf.getvalue()


def _axes():
    import matplotlib

    matplotlib.use("Agg")  # no display: render to memory
    import matplotlib.pyplot as plt

    return plt.subplots(figsize=(6.0, 3.2), dpi=100)


def _png(fig) -> bytes:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def line_plot(curves: dict[str, list[float]], title: str, xlabel: str, ylabel: str, smooth: int = 20,
              log_y: bool = True) -> bytes:
    """PNG of one or more curves (moving average over ``smooth`` points)."""
    fig, ax = _axes()
    for label, ys in curves.items():
        y = np.asarray(ys, dtype=float)
        if len(y) == 0:
            continue
        if smooth > 1 and len(y) > smooth:
            y = np.convolve(y, np.ones(smooth) / smooth, mode="valid")
        ax.plot(np.arange(len(y)) + (smooth if len(ys) > smooth else 1), y, label=label, linewidth=1.2)
    if log_y:
        ax.set_yscale("log")
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _png(fig)


def bar_plot(rows: list[dict], title: str) -> bytes:
    """Success rate with Wilson 95 % intervals per (variant, target) cell of one task."""
    fig, ax = _axes()
    labels = [r["variant"] if r.get("mode") == REPLAY_MODE else  # the baseline: no target, no cue
              f"{r['variant']}/{r['target'][0].upper()}" + ("+fb" if r.get("mode") == "feedback" else "")
              + ("" if r.get("cues", "expert") == "expert" else f"+{r['cues']}") for r in rows]
    rates = np.array([100 * r["success_rate"] for r in rows])
    err = np.array([[100 * (r["success_rate"] - r["ci_low"]) for r in rows],
                    [100 * (r["ci_high"] - r["success_rate"]) for r in rows]])
    err = np.clip(err, 0.0, None)  # tables written before wilson_interval pinned 100 % to exactly 1
    ax.bar(labels, rates, yerr=err, capsize=3, color="#4a7bb7")
    ax.set_ylim(0, 100)
    ax.set_ylabel("success %")
    ax.set_title(title, fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    return _png(fig)


def curve_plot(steps: list[int], rates: list[float], cis: list[tuple[float, float]]) -> bytes:
    """Success % against training step, with its 95 % band."""
    fig, ax = _axes()
    lo, hi = np.array(cis).T
    ax.fill_between(steps, lo, hi, alpha=0.2)
    ax.plot(steps, rates, marker="o")
    ax.set_ylim(0, 100)
    ax.set_xlabel("predictor training step")
    ax.set_ylabel("success %")
    ax.grid(alpha=0.3)
    return _png(fig)


# --- HTML ------------------------------------------------------------------------------------------------
def _fmt(value, digits: int = 4) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return html.escape(str(value))


def _table(headers: list[str], rows: list[list], table_id: str) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in headers)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in row) + "</tr>" for row in rows)
    return f'<table id="{table_id}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def _source(key: str | list[str] | None) -> str:
    if not key:
        return ""
    if isinstance(key, list):  # a row merged from several artifacts (Table 2: the seed blocks)
        return " ".join(_source(k) for k in key)
    return f'<a href="#lineage-{html.escape(key)}">{html.escape(key)}</a>'


def _figure(fig: Figure) -> str:
    b64 = base64.b64encode(fig.data).decode()
    cap = f"<figcaption>{html.escape(fig.title)}{': ' + html.escape(fig.caption) if fig.caption else ''}</figcaption>"
    return f'<figure><img alt="{html.escape(fig.title)}" src="data:{fig.mime};base64,{b64}">{cap}</figure>'


CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1200px; color: #222; }
h1 { font-size: 1.5em; } h2 { border-bottom: 1px solid #ccc; padding-bottom: .2em; margin-top: 2em; }
table { border-collapse: collapse; margin: .8em 0; font-size: .9em; }
th, td { border: 1px solid #ccc; padding: .25em .6em; text-align: right; }
th { background: #f0f0f0; } td:first-child, th:first-child { text-align: left; }
tr.paper td { color: #777; font-style: italic; }
figure { display: inline-block; margin: .5em; vertical-align: top; }
figure img { max-width: 100%; image-rendering: pixelated; border: 1px solid #ddd; }
figcaption { font-size: .8em; color: #555; max-width: 560px; }
.note { color: #555; font-size: .9em; } code { background: #f4f4f4; padding: 0 .2em; }
"""


def scene_drops(keyframe_rows: list[dict]) -> list[dict]:
    """Per (dataset, method) with both a seen-scene (``heldout``) and an ``unseen`` row: SSIM and task-state
    error on each, and the SSIM drop (seen minus unseen)."""
    by_key = {(r["dataset"], r["method"], r["split"]): r for r in keyframe_rows}
    out = []
    for (dataset, method, split), seen in by_key.items():
        unseen = by_key.get((dataset, method, "unseen"))
        if split != "heldout" or unseen is None:
            continue
        out.append({"dataset": dataset, "method": method, "ssim_seen": seen["ssim"], "ssim_unseen": unseen["ssim"],
                    "ssim_drop": seen["ssim"] - unseen["ssim"], "task_state_seen": seen.get("task_state_error"),
                    "task_state_unseen": unseen.get("task_state_error")})
    return out


def render_html(content: ReportContent, figures: list[Figure]) -> str:
    c = content
    parts = [f"<h1>SWEET pipeline evaluation report</h1><p class='note'>Run <code>{html.escape(c.run_id)}</code>, "
             f"profile <code>{html.escape(c.profile)}</code>, {html.escape(c.created)}. Every number below is in "
             "<code>report.json</code>; the last column of each table names the asset it came from, whose data and "
             "code versions are in the lineage table.</p>"]
    for note in c.notes:
        parts.append(f"<p class='note'>{html.escape(note)}</p>")

    parts.append("<h2 id='table1'>Table 1: keyframe prediction (held-out transitions)</h2>")
    rows = [[_fmt(r["dataset"]), _fmt(r["split"]), _fmt(r["method"]), _fmt(r["mse"]), _fmt(r["psnr"], 2),
             _fmt(r["ssim"]), _fmt(r.get("lpips")), _fmt(r.get("task_state_error"), 2), _fmt(r.get("n")),
             _source(r.get("source"))] for r in c.keyframe_metrics]
    rows += [[f"{p['dataset']} (paper)", "test", _fmt(p["method"]), _fmt(p["mse"], 5), _fmt(p["psnr"], 2),
              _fmt(p["ssim"]), _fmt(p["lpips"]), "", "", "paper"] for p in PAPER_TABLE1]
    table = _table(["dataset", "split", "method", "MSE", "PSNR", "SSIM", "LPIPS", "task-state err (px)", "n",
                    "from"], rows, "keyframe-metrics")
    parts.append(table.replace("<tr><td>RoboMimic (paper)", "<tr class='paper'><td>RoboMimic (paper)"))
    drops = scene_drops(c.keyframe_metrics)
    if drops:
        parts.append("<p class='note'>split <code>heldout</code>: held-out episodes in the training scenes; "
                     "<code>unseen</code>: episodes rendered in a scene variant never trained on (material tints, "
                     "dimmer light). The drop from one to the other, per method:</p>")
        parts.append(_table(["dataset", "method", "SSIM seen", "SSIM unseen", "SSIM drop", "task-state seen (px)",
                             "task-state unseen (px)"],
                            [[_fmt(d["dataset"]), _fmt(d["method"]), _fmt(d["ssim_seen"]), _fmt(d["ssim_unseen"]),
                              _fmt(d["ssim_drop"]), _fmt(d["task_state_seen"], 2), _fmt(d["task_state_unseen"], 2)]
                             for d in drops], "scene-drop"))
    if c.controllability:
        parts.append("<h2 id='controllability'>Does the cue steer the plan? (held-out transitions)</h2>"
                     "<p class='note'>Each cue's end point moved by 8 / 16 / 24 px (at 128 px) in 8 directions, inside "
                     "where the same subtask's training keyframes end; the task-state probe reads the gripper from "
                     "each edit. Distances in px from the moved end point; language only and the nearest training "
                     "keyframe ignore the cue by construction. The keyframe retrieved for the moved cue, before the "
                     "edit: its distance as the probe reads it, split into the bank's gap (the cue's end to where "
                     "that exemplar's gripper ended in the simulator) and the probe's error on it. Shift "
                     "response: plan displacement per px of cue displacement (1 follows, 0 ignores). Colour: the "
                     "cue drawn with the other end state (and the "
                     "keyframe the planner retrieves for it, before the edit: a miss there is the bank's); the "
                     "probe's own agreement on the true keyframes says whether that column can be read; its "
                     "open/closed agreement on all real held-out frames (labelled from the gripper command) beside "
                     "it, on those whose fingers show the command (settled: for ~6-8 frames after a switch they are "
                     "still moving), and that of its context readout (from the arm's pose, not the fingers; "
                     "open/closed is read by the finger reader, a crop around the gripper), and its gripper error "
                     "on displaced-arm frames it never trained on (counterfactual "
                     "exemplars of held-back episodes): the resolution of the cue-following column. Object once: in "
                     "the held-out episodes' successive plans, keyframes where the object has "
                     "moved and is not found left at its start (template match) while the probe reads it nearer "
                     "where it went; duplicated: found at its start too. The same measure on the true keyframes "
                     "checks the measure itself.</p>")
        rows = []
        for r in c.controllability:
            if not r.get("available"):
                rows.append([_fmt(r["task"]), "n/a: " + _fmt(r.get("reason"))] + [""] * 17 + [_source(r.get("source"))])
                continue
            rows.append([_fmt(r["task"]), _fmt(r["displaced_cues"]), _fmt(r["cue_following_px"], 1),
                         _fmt(r["language_only_px"], 1), _fmt(r["nearest_px"], 1), _retrieved_cell(r),
                         _fmt(r["shift_response"], 2),
                         _fmt(r["true_cue_gripper_px"], 1), _fmt(r["colour_agreement_flipped"], 2),
                         _fmt(r.get("colour_agreement_flipped_retrieved_keyframe"), 2),
                         _fmt(r["probe_agreement_on_true_keyframes"], 2),
                         _fmt(r.get("probe_gripper_px_on_real_frames"), 1),
                         _fmt(r.get("probe_state_agreement_on_real_frames"), 2),
                         _fmt(r.get("probe_state_agreement_on_settled_real_frames"), 2),
                         _fmt(r.get("probe_context_state_agreement_on_real_frames"), 2),
                         _fmt(r.get("probe_gripper_px_on_displaced_frames"), 1),
                         *_presence_cells(r.get("plan_objects", {}).get("heldout")), _source(r.get("source"))])
        parts.append(_table(["task", "moved cues", "cue following (px)", "language only (px)",
                             "nearest keyframe (px)", "cue-retrieved keyframe alone (px: read; bank gap, probe error)",
                             "shift response", "gripper px, true cue",
                             "colour agreement (other colour)", "retrieved keyframe alone (other colour)",
                             "probe on true keyframes (colour)",
                             "probe gripper px (real frames)", "probe open/closed (real frames)",
                             "probe open/closed (settled real frames)", "probe context readout (real frames)",
                             "probe gripper px (displaced arms)",
                             "object once (held-out plans)", "duplicated", "once on true keyframes", "from"], rows,
                            "controllability"))
    lpips_reasons = sorted({r["lpips_unavailable"] for r in c.keyframe_metrics if r.get("lpips_unavailable")})
    for reason in lpips_reasons:
        parts.append(f"<p class='note'>LPIPS n/a: {html.escape(reason)}</p>")

    parts.append("<h2 id='table2'>Table 2: closed-loop success (held-out seeds)</h2>")
    rows = []
    for r in c.success_rates:
        paper = PAPER_TABLE2.get((r["task"], r["target"]))
        one_shot = paper and r.get("mode") == "one-shot" and r.get("cues", "expert") == "expert"
        paper_value = paper[("real", "gen", "mix").index(r["variant"])] if one_shot else None
        rows.append([_fmt(r["task"]), _fmt(r["variant"]), _fmt(r["target"]), _fmt(r.get("mode")),
                     _fmt(r.get("cues", "expert")), _fmt(r["trials"]),
                     _fmt(r["successes"]), f"{100 * r['success_rate']:.1f}",
                     f"{100 * r['ci_low']:.1f} - {100 * r['ci_high']:.1f}",
                     _fmt(None if r.get("endpoint_mse") is None else 1e4 * r["endpoint_mse"], 2),
                     _fmt(r.get("failed_never_lifted")), _fmt(r.get("failed_after_lift")),
                     _fmt(paper_value, 1), _source(r.get("source"))])
    parts.append(_table(["task", "predictor trained on", "target keyframes", "mode", "cues", "trials", "successes",
                         "success %", "95% CI (Wilson)", "endpoint MSE (cm²)", "failed, never lifted",
                         "failed after a lift", "paper success %", "from"], rows, "success-rates"))
    if not c.success_rates:
        parts.append("<p class='note'>No closed-loop evaluation in this run.</p>")
    if any(r.get("mode") == REPLAY_MODE for r in c.success_rates):
        parts.append("<p class='note'>nearest-demo replay: on the same seeds, the training demonstration whose "
                     "object started nearest (position and yaw) replayed open loop, without camera or model; a "
                     "predictor not above it does no better than repeating the nearest trajectory.</p>")

    parts.append("<h2 id='cost'>Cost</h2>")
    rows = [[_fmt(r["method"]), _fmt(r.get("task")), _fmt(r["seconds_per_plan"], 3), _fmt(r.get("keyframes_per_plan")),
             _fmt(r.get("frames_generated_per_plan")), _fmt(r["device"]), _fmt(r.get("image_size")),
             _source(r.get("source"))] for r in c.latency]
    parts.append(_table(["method", "task", "seconds per plan", "keyframes", "frames generated", "device",
                         "resolution (px)", "from"], rows, "latency"))
    parts.append(f"<p class='note'>Paper: {html.escape(PAPER_LATENCY)}.</p>")
    if c.cost:
        rows = [[_fmt(r["what"]), _fmt(r["value"], 3), _fmt(r["unit"]), _source(r.get("source"))] for r in c.cost]
        parts.append(_table(["what", "value", "unit", "from"], rows, "cost"))

    parts.append("<h2 id='filter'>Edit filter</h2>")
    rows = [[_fmt(r["task"]), _fmt(r["edits"]), _fmt(r["passed"]), f"{100 * r['pass_rate']:.1f}",
             *[_fmt(r["failed"].get(k)) for k in ("background_distortion", "object_disappearance",
                                                 "robot_inconsistency", "wrong_task_state")],
             _fmt(r.get("true_keyframes_passed")), _source(r.get("source"))] for r in c.filter_stats]
    parts.append(_table(["task", "edits", "passed", "pass %", "failed: background", "failed: object",
                         "failed: robot", "failed: task state", "true keyframes passed", "from"], rows,
                        "filter-stats"))

    for section, title in (("pictures", "Keyframe plans"), ("rollouts", "Rollouts"), ("plots", "Training and success")):
        figs = [f for f in figures if f.section == section]
        if figs:
            parts.append(f"<h2 id='{section}'>{title}</h2>" + "".join(_figure(f) for f in figs))

    parts.append("<h2 id='lineage'>Lineage</h2>")
    rows = []
    for key, info in sorted(c.lineage.items()):
        rows.append([f'<span id="lineage-{html.escape(key)}">{html.escape(key)}</span>',
                     _fmt(info.get("data_version")), _fmt(info.get("code_version")), _fmt(info.get("run_id")),
                     _fmt(info.get("created"))])
    parts.append(_table(["asset", "data version", "code version", "Dagster run", "created"], rows, "lineage-table"))
    body = "\n".join(parts)
    return (f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>SWEET report {html.escape(c.run_id)}"
            f"</title><style>{CSS}</style></head><body>{body}</body></html>")


def write_report(home: Path, content: ReportContent, figures: list[Figure]) -> Path:
    """Write ``<home>/reports/<run id>/report.{html,json}`` (temp dir, then rename) and point
    ``<home>/reports/latest`` at it (a symlink swapped atomically). Returns the report directory."""
    reports = Path(home) / "reports"
    reports.mkdir(parents=True, exist_ok=True)
    final = reports / content.run_id
    tmp = reports / f".{content.run_id}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    (tmp / "report.json").write_text(json.dumps(content.to_json(), indent=1))
    (tmp / "report.html").write_text(render_html(content, figures))
    if final.exists():
        shutil.rmtree(final)
    tmp.rename(final)
    link_tmp = reports / f".latest.tmp-{os.getpid()}"
    if link_tmp.is_symlink() or link_tmp.exists():
        link_tmp.unlink()
    link_tmp.symlink_to(content.run_id)
    link_tmp.replace(reports / "latest")
    return final


def _retrieved_cell(row: dict) -> str:
    """The cue-retrieved keyframe's distance, with its bank gap and probe error where the bank recorded ends."""
    read = row.get("cue_retrieved_keyframe_px")
    if read is None:
        return "n/a"
    gap, probe = row.get("cue_retrieved_recorded_end_px"), row.get("probe_error_on_retrieved_px")
    return f"{read:.1f}" + ("" if gap is None else f" ({gap:.1f}, {probe:.1f})")


def _presence_cells(p: dict | None) -> list[str]:
    """(once, duplicated, once on the true keyframes) as 'k/n' of the keyframes where the object moved."""
    if not p or not p.get("keyframes"):
        return ["n/a"] * 3
    n, truth = p["keyframes"], p.get("true_keyframes", {})
    return [f"{p['counts']['once']}/{n}", f"{p['counts']['duplicated']}/{n}",
            f"{truth['counts']['once']}/{truth['keyframes']}" if truth.get("keyframes") else "n/a"]
