"""The annotation page: a person sets keyframes and clicks the gripper in headless Chromium, and the file
it writes is a valid sweet-annotations/1 file; bad saves are refused by name."""

import json
import socket
import threading
import time

import pytest
from recordings import import_can_logs

from sweet_pipeline.keyframes.annotation_app import AnnotationSession, make_app
from sweet_pipeline.keyframes.annotation_io import AnnotationError, load_annotations
from sweet_pipeline.tasks import get_task_spec


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return import_can_logs(tmp_path_factory.mktemp("annotate"), logs=2)


def test_a_save_is_validated_and_written_atomically(dataset, tmp_path):
    session = AnnotationSession(dataset, get_task_spec("can"), tmp_path / "can.json")
    info = session.episode_info(0)
    assert info["num_frames"] == 14 and len(info["keyframes"]) == 4  # proposed from the gripper signal
    good = {"keyframes": [0, 6, 9, 12], "points": [[0.2, 0.3], [0.3, 0.4], [0.5, 0.4], [0.5, 0.4]],
            "texts": ["grasp it", "carry it", "let go"]}
    for bad, field in [({**good, "keyframes": [0, 6, 6, 12]}, "keyframes"), ({**good, "keyframes": [0, 6, 9]},
                       "keyframes"), ({**good, "points": good["points"][:3]}, "points"),
                       ({**good, "points": [[0.2, 1.3]] + good["points"][1:]}, "points"),
                       ({**good, "texts": ["grasp it", " ", "let go"]}, "texts")]:
        with pytest.raises(AnnotationError) as err:
            session.save(0, bad)
        assert err.value.field == field
    assert not (tmp_path / "can.json").exists()  # nothing written by a refused save
    assert session.save(0, good) == {"annotated": 1, "file": str(tmp_path / "can.json")}
    _, annotations = load_annotations(tmp_path / "can.json", {0: 14, 1: 14})
    assert annotations[0].keyframe_indices == [0, 6, 9, 12]
    assert [t.gripper_transition for t in annotations[0].transitions] == ["open->closed", "closed->closed",
                                                                          "closed->open"]
    assert annotations[0].transitions[1].text == "carry it" and annotations[0].source == "annotate"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_clicking_through_one_episode_in_headless_chromium(dataset, tmp_path):
    import uvicorn
    from playwright.sync_api import sync_playwright

    from sweet_pipeline.evaluation.browser import CHROMIUM_ARGS, find_chromium

    out = tmp_path / "can.json"
    port = _free_port()
    server = uvicorn.Server(uvicorn.Config(make_app(AnnotationSession(dataset, get_task_spec("can"), out)),
                                           host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    for _ in range(100):
        if server.started:
            break
        time.sleep(0.05)
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=find_chromium(), args=CHROMIUM_ARGS)
            page = browser.new_page()
            page.goto(f"http://127.0.0.1:{port}/")
            page.wait_for_selector("#set3")
            for m, frame in enumerate([0, 5, 9, 13]):
                page.evaluate(f"() => {{const s = document.getElementById('slider'); s.value = {frame}; "
                              "s.dispatchEvent(new Event('input'));}")
                page.click(f"#set{m}")
                page.click(f"#pt{m}")
                page.click("#frame", position={"x": 100 + 40 * m, "y": 150})
            page.fill("#text2", "Carry the can to the right.")
            page.click("#save")
            page.wait_for_function("document.getElementById('status').textContent.startsWith('saved')")
            # a refused save says why on the page
            page.evaluate("() => { const s = document.getElementById('slider'); s.value = 2; "
                          "s.dispatchEvent(new Event('input')); }")
            page.click("#set3")
            page.click("#save")
            page.wait_for_function("document.getElementById('status').textContent.startsWith('refused')")
            assert "must increase" in page.text_content("#status")
            browser.close()
    finally:
        server.should_exit = True
        thread.join(timeout=5)
    _, annotations = load_annotations(out, {0: 14, 1: 14})
    a = annotations[0]
    assert a.keyframe_indices == [0, 5, 9, 13]
    assert a.transitions[1].text == "Carry the can to the right."
    assert a.transitions[0].start_point[0] == pytest.approx(100 / 384, abs=0.01)
    assert a.transitions[2].end_point[0] == pytest.approx(220 / 384, abs=0.01)
    assert json.loads(out.read_text())["schema"] == "sweet-annotations/1"
