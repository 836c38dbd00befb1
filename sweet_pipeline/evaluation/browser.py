"""Open a report in headless Chromium (Debian's ``chromium``, driven by Playwright): which pictures
decoded, which tables have rows, and a full-page screenshot. Used by the report test and by
``python -m benchmarks.report_screenshot``."""

from __future__ import annotations

import shutil
from pathlib import Path

# Flags for a closed network: without the background-networking ones Chromium keeps trying to reach
# Google's hosts (refused here), many connections at a time.
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]


def find_chromium() -> str:
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        raise FileNotFoundError("chromium is not installed (scripts/setup.sh installs Debian's chromium)")
    return path


def inspect_page(html_path: Path, screenshot: Path | None = None, width: int = 1280) -> dict:
    """{'images': [{alt, ok, type}], 'tables': {id: body rows}} of the loaded page; writes the screenshot."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError as exc:  # a dev dependency: pip install -e '.[dev]'
        raise ImportError("playwright is needed to drive chromium: pip install -e '.[dev]'") from exc
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=find_chromium(), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": width, "height": 900})
            page.goto(Path(html_path).resolve().as_uri(), wait_until="load")
            images = page.evaluate("""() => Array.from(document.images).map(
                i => ({alt: i.alt, ok: i.complete && i.naturalWidth > 0, type: i.src.slice(5, 15)}))""")
            tables = page.evaluate("""() => Object.fromEntries(Array.from(document.querySelectorAll('table')).map(
                t => [t.id, t.querySelectorAll('tbody tr').length]))""")
            if screenshot is not None:
                page.screenshot(path=str(screenshot), full_page=True)
        finally:
            browser.close()
    return {"images": images, "tables": tables}
