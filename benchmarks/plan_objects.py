"""Benchmark: does the moved object appear once in the held-out plans? (issue #19's duplicated-object bar)

Reads a materialised store's ``edited_targets`` (each held-out episode's successive plan from its first
frame) and ``task_state_probe``, and runs ``sweet_pipeline.evaluation.cue_control.held_out_plan_presence`` (through
``resources.artifacts.held_out_plan_objects``),
the measure the ``cue_controllability`` asset stores: on each keyframe where the object has moved off its
start patch, is the first frame's object patch still found at its start (left behind), and does the probe
read the object nearer where it went (present)? The same measure on the true keyframes is printed
beside it as the check of the measure.

    SWEET_HOME=/tmp/fresh21/.sweet python -m benchmarks.plan_objects [--tasks lift,can,square] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from resources import ArtifactStore
from resources.artifacts import PROBE, held_out_plan_objects
from sweet_pipeline.evaluation.probe import load_probe
from sweet_pipeline.paths import sweet_home
from sweet_pipeline.tasks import TASK_NAMES


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--store", default=None, help="artifact store root (default $SWEET_HOME, else ./.sweet)")
    p.add_argument("--tasks", default=",".join(TASK_NAMES), help="comma-separated tasks (default: all)")
    p.add_argument("--splits", default="heldout,unseen", help="comma-separated held-out splits (default both)")
    p.add_argument("--json", type=Path, default=None, help="also write every keyframe's row here")
    args = p.parse_args(argv)
    store = ArtifactStore(root=args.store or str(sweet_home()))
    out = {}
    for task in args.tasks.split(","):
        probe = load_probe(store.path(PROBE, task))
        for split, r in held_out_plan_objects(store, task, probe, tuple(args.splits.split(","))).items():
            out[f"{task}/{split}"] = r
            t = r["true_keyframes"]
            print(f"{task:7s} {split:8s} {r['episodes']} episodes, {r['keyframes']} keyframes with the object moved: "
                  f"plans {r['counts']} | true keyframes {t['counts']}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
