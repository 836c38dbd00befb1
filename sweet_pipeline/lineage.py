"""Lineage of any number in a report: the chain of artifacts it was computed from.

A report (``reports/<run>/report.json``) gives every row a ``source`` (the artifact that holds the
number, e.g. ``closed_loop_eval[lift]``) and a ``lineage`` table: for each artifact its data version,
code version (with the ``+cfg-<hash>`` of the settings it read), the Dagster run that materialised it
and the data versions of its inputs. Walking the inputs from the source gives the whole chain, down
to the episodes, without Dagster (the store's manifests hold the same facts).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from sweet_pipeline.errors import InputError
from sweet_pipeline.paths import artifact_dir

SECTIONS = ("success_rates", "keyframe_metrics", "controllability", "latency", "filter_stats", "cost")


@dataclass
class LineageNode:
    key: str  # asset[partition]
    data_version: str | None
    code_version: str | None
    run_id: str | None
    created: str | None
    path: Path
    current_version: str | None  # what the store holds now (None: not materialised any more)
    inputs: list[LineageNode] = field(default_factory=list)


def split_key(key: str) -> tuple[str, str | None]:
    """``"trained_predictor[lift|mix]"`` -> (``trained_predictor``, ``lift|mix``); ``"planner_lora"`` ->
    (``planner_lora``, None)."""
    if key.endswith("]") and "[" in key:
        name, partition = key[:-1].split("[", 1)
        return name, partition
    return key, None


def _input_key(input_name: str, consumer_partition: str | None, table: dict, home) -> str:
    """Manifests write an input of the consumer's own partition by its bare name ("filtered_edits" inside
    mixed_dataset[lift]) and an unpartitioned one the same way ("planner_lora"): tell them apart by what
    the report's lineage table (else the store) holds."""
    if "[" in input_name or consumer_partition is None:
        return input_name
    task = consumer_partition.split("|")[0]
    candidate = f"{input_name}[{task}]"
    if candidate in table or (input_name not in table and artifact_dir(input_name, task, home).exists()):
        return candidate
    return input_name


def find_row(report: dict, field_path: str, report_path: Path) -> dict:
    """The report row ``field_path`` names: ``<section>.<value>.<value>...``, each value matching one of the
    row's values (``lift`` also matches ``robomimic-lift``), e.g. ``success_rates.lift.mix.generated``."""
    section, *parts = field_path.split(".")
    if section not in SECTIONS:
        raise InputError(report_path, f"no section {section!r}; choose one of {', '.join(SECTIONS)}", field=field_path)
    rows = report.get(section) or []

    def matches(row: dict, part: str) -> bool:
        values = [str(v) for v in row.values() if isinstance(v, str | int | float)]
        return any(v == part or v.endswith(f"-{part}") for v in values)

    # values may hold dots themselves ("wan2.2-ti2v+arrow"): rejoin the longest run of parts that names one
    known = {str(v) for r in rows for v in r.values() if isinstance(v, str | int | float)}
    tokens, i = [], 0
    while i < len(parts):
        j = next((j for j in range(len(parts), i + 1, -1) if ".".join(parts[i:j]) in known), i + 1)
        tokens.append(".".join(parts[i:j]))
        i = j
    parts = tokens

    hits = [r for r in rows if all(matches(r, p) for p in parts)]
    if len(hits) > 1 and section == "success_rates":
        # the headline cell unless named: one-shot, cues from the seed's expert path
        hits = [r for r in hits if r.get("mode") == "one-shot"] or hits
        hits = [r for r in hits if r.get("cues", "expert") == "expert"] or hits
    if len(hits) > 1 and section == "keyframe_metrics":
        hits = [r for r in hits if r.get("split") == "heldout"] or hits  # seen-scene rows unless unseen is named
    if not hits:
        raise InputError(report_path, f"no {section} row matches {parts}", field=field_path)
    if len(hits) > 1:
        sample = "; ".join(", ".join(f"{k}={v}" for k, v in r.items() if isinstance(v, str) and k != "source")
                           for r in hits[:4])
        raise InputError(report_path, f"{len(hits)} rows match {parts}, name more values ({sample} ...)",
                         field=field_path)
    return hits[0]


def lineage_tree(report: dict, source: str, home: str | Path | None, variant: str | None = None) -> LineageNode:
    """The chain of artifacts behind ``source``, from the report's lineage table (inputs missing from it,
    e.g. written by an older report, are read from the store's manifests). ``variant`` keeps only that
    predictor variant's checkpoint (a closed-loop table holds all three; a row comes from one)."""
    table = report.get("lineage", {})
    seen: dict[str, LineageNode] = {}

    def node(key: str) -> LineageNode:
        if key in seen:
            return seen[key]
        name, partition = split_key(key)
        path = artifact_dir(name, partition, home)
        manifest_path = path / "_sweet_manifest.json"
        manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
        entry = table.get(key) or {k: manifest.get(k) for k in ("data_version", "code_version", "inputs")}
        n = LineageNode(key=key, data_version=entry.get("data_version"), code_version=entry.get("code_version"),
                        run_id=entry.get("run_id"), created=entry.get("created"), path=path,
                        current_version=manifest.get("data_version"))
        seen[key] = n
        keys = [_input_key(i, partition, table, home) for i in sorted(entry.get("inputs") or {})]
        if variant:
            keys = [k for k in keys if not (k.startswith("trained_predictor[") and not k.endswith(f"|{variant}]"))]
        n.inputs = [node(k) for k in keys]
        return n

    return node(source)


def format_tree(root: LineageNode, shown: set[str] | None = None) -> list[str]:
    """The chain below ``root``, one line per artifact and one for its path; an artifact already in ``shown``
    (printed above, in this tree or an earlier one) is named once more, not expanded."""
    lines: list[str] = []

    def visit(n: LineageNode, depth: int, shown: set[str]) -> None:
        pad = "  " * depth + ("<- " if depth else "")
        now = "" if n.current_version == n.data_version else (
            f"  [store now holds {n.current_version}]" if n.current_version else "  [no longer in the store]")
        if n.key in shown:
            lines.append(f"{pad}{n.key}  (above)")
            return
        shown.add(n.key)
        lines.append(f"{pad}{n.key}  data {n.data_version}  code {n.code_version}  run {n.run_id or '-'}"
                     f"  {n.created or ''}{now}")
        lines.append(f"{'  ' * depth}{'   ' if depth else ''}{n.path}")
        for i in n.inputs:
            visit(i, depth + 1, shown)

    visit(root, 0, set() if shown is None else shown)
    return lines


def load_report(report: str | Path | None, home: str | Path | None) -> tuple[dict, Path]:
    from sweet_pipeline.paths import sweet_home

    path = Path(report) if report else Path(home or sweet_home()) / "reports" / "latest" / "report.json"
    if path.is_dir():
        path = path / "report.json"
    if not path.is_file():
        raise InputError(path, "no report here; materialise evaluation_report (make run) or pass --report")
    try:
        return json.loads(path.read_text()), path
    except (OSError, ValueError) as exc:
        raise InputError(path, f"not a readable report ({exc})") from exc
