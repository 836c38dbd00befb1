"""`dagster dev` serves the asset graph: start it on a free loopback port, ask GraphQL, stop it."""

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
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            raise AssertionError("dagster dev did not stop on SIGTERM") from None
        # its child processes (webserver, code server) go with it
        time.sleep(1)
