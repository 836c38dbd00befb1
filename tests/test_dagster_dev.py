"""`dagster dev` serves the asset graph: start it on a free loopback port, ask GraphQL for the report's whole
upstream chain, open the asset graph and the report's lineage in headless Chromium, stop it."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _restore_sigint():
    # started from a non-interactive shell, SIGINT is inherited as ignored and dagster dev then
    # ignores SIGTERM too; restoring the default lets SIGTERM stop it cleanly
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_dagster_dev_serves_the_asset_graph(tmp_path):
    port = _free_port()
    env = {**os.environ, "DAGSTER_HOME": str(tmp_path), "SWEET_HOME": str(tmp_path / "store"), "SWEET_PROFILE": "tiny"}
    dagster = Path(sys.executable).with_name("dagster")
    proc = subprocess.Popen([str(dagster), "dev", "-w", "workspace.yaml", "-h", "127.0.0.1", "-p", str(port)],
                            cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            preexec_fn=_restore_sigint, start_new_session=True)
    query = json.dumps({"query": "{ assetNodes { assetKey { path } dependencyKeys { path } } }"}).encode()
    try:
        deadline, nodes = time.time() + 180, None
        while time.time() < deadline and nodes is None:
            try:
                req = urllib.request.Request(f"http://127.0.0.1:{port}/graphql", data=query,
                                             headers={"Content-Type": "application/json"})
                body = json.loads(urllib.request.urlopen(req, timeout=10).read())
                nodes = body["data"]["assetNodes"] or None
            except (OSError, KeyError, TypeError, ValueError):
                time.sleep(2)
        assert nodes, "dagster dev did not serve the asset graph within 180 s"
        graph = {n["assetKey"]["path"][0]: sorted(d["path"][0] for d in n["dependencyKeys"]) for n in nodes}
        assert graph["arrow_frames"] == ["keyframe_annotations", "raw_episodes"]
        assert graph["keyframe_annotations"] == ["raw_episodes"]
        # the report's upstream chain, transitively: every stage a Table 2 number comes from
        upstream, todo = set(), ["evaluation_report"]
        while todo:
            for parent in graph[todo.pop()]:
                if parent not in upstream:
                    upstream.add(parent)
                    todo.append(parent)
        assert upstream >= {"closed_loop_eval", "trained_predictor", "mixed_dataset", "filtered_edits",
                            "edited_targets", "planner_lora", "planner_base", "arrow_frames", "keyframe_annotations",
                            "raw_episodes", "video_baseline", "video_baseline_model", "task_state_probe",
                            "imported_recordings"}
        _screenshots(port, tmp_path)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            raise AssertionError("dagster dev did not stop on SIGTERM") from None
        # its child processes (webserver, code server) go with it
        time.sleep(1)


def _screenshots(port: int, out: Path) -> None:
    """The UI itself, in headless Chromium: the global asset graph (its groups) and the report's upstream
    lineage (its assets) render; screenshots under ``out`` (docs/dagster_lineage.png is the second)."""
    from playwright.sync_api import sync_playwright

    from sweet_pipeline.evaluation.browser import CHROMIUM_ARGS, find_chromium

    pages = [("asset_graph", "/asset-groups", ["data", "planner", "predictor", "video_baseline"]),
             ("report_lineage", "/assets/evaluation_report?view=lineage&lineageScope=upstream&lineageDepth=20",
              ["raw_episodes", "planner_lora", "closed_loop_eval", "evaluation_report"])]
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=find_chromium(), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1600, "height": 1000})
            for name, url, names in pages:
                page.goto(f"http://127.0.0.1:{port}{url}", wait_until="domcontentloaded")
                page.wait_for_function("names => names.every(n => document.body.innerText.includes(n))", arg=names,
                                       timeout=90_000)
                page.wait_for_timeout(3000)  # the UI's first-visit newsletter dialog opens late
                skip = page.get_by_role("button", name="Skip")
                if skip.count():
                    skip.first.click()
                    skip.first.wait_for(state="detached", timeout=10_000)
                assert "Not all upstream/downstream assets shown" not in page.inner_text("body")
                page.wait_for_timeout(1500)  # let the layout settle before the picture
                page.screenshot(path=str(out / f"{name}.png"))
                assert (out / f"{name}.png").stat().st_size > 10_000
        finally:
            browser.close()
