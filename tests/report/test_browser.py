"""The report in real headless Chromium (the one the pipeline made of the sample session,
and the example report): loads offline, no failed request, no console error,
a screenshot that is not blank, no sideways scrolling on a laptop, and it prints.

Uses Debian's /usr/bin/chromium (``.ci/run`` installs it) through playwright; skips with a
reason where either is absent. Set MEASURE_SCREENSHOTS=DIR to keep the PNGs for a look.
"""

from __future__ import annotations

import io
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from measure.report import page as R

pytestmark = pytest.mark.browser

CHROMIUM = Path(os.environ.get("MEASURE_CHROMIUM", "/usr/bin/chromium"))
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]
LAPTOP = {"width": 1366, "height": 768}
A4_CSS_PX = {"width": 700, "height": 990}  # 210 mm − 2 × 13 mm margins at 96 px/inch
MIN_PIXEL_STD = 8.0  # gray levels: a blank or single-colour page is ~0
FIGURES = 9  # every figure of a full table session (the example report has them all too)


@pytest.fixture(scope="module")
def browser():
    if not CHROMIUM.is_file():
        pytest.skip(f"chromium not found at {CHROMIUM} (.ci/run installs Debian's chromium)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright not installed")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=ARGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def report_file(tmp_path_factory):
    results, inputs = R.example_report(seed=5, n_params=3)
    path = tmp_path_factory.mktemp("report") / "report.html"
    path.write_text(R.render_report(results, inputs), encoding="utf-8")
    return path


def _open(browser, path: Path, **context):
    """Open ``path`` offline; returns (page, console errors, failed and external requests)."""
    ctx = browser.new_context(offline=True, viewport=LAPTOP, **context)
    page = ctx.new_page()
    errors, failed, external = [], [], []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("requestfailed", lambda r: failed.append(r.url))

    def route(r):
        url = r.request.url
        if url.startswith(("file:", "data:")):
            r.continue_()
        else:
            external.append(url)
            r.abort()

    page.route("**/*", route)
    page.goto(path.as_uri(), wait_until="load")
    return page, errors, failed, external


def _pixel_std(png: bytes) -> float:
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=float)
    return float(img.std())


def _keep(png: bytes, name: str) -> None:
    keep = os.environ.get("MEASURE_SCREENSHOTS")
    if keep:
        Path(keep).mkdir(parents=True, exist_ok=True)
        (Path(keep) / name).write_bytes(png)


@pytest.fixture(scope="module", params=["pipeline", "example"])
def any_report(request, report_file, pipeline_report):
    """The report the pipeline made of the sample session, and the example report."""
    return pipeline_report if request.param == "pipeline" else report_file


def test_report_loads_offline_without_errors(browser, any_report):
    page, errors, failed, external = _open(browser, any_report)
    try:
        assert errors == []
        assert failed == []
        assert external == []
        assert page.title().endswith("lens report")
        # every figure rendered with a size
        sizes = page.eval_on_selector_all(
            "figure svg", "els => els.map(e => [e.clientWidth, e.clientHeight])")
        assert len(sizes) == FIGURES and all(w > 200 and h > 80 for w, h in sizes), sizes
        text = page.inner_text("main")
        assert "left out" not in text and "could not be drawn" not in text
        # embedded rasters (data: PNG inside the SVGs) decoded: nothing failed above
        # readable on a laptop: no sideways scrolling
        overflow = page.evaluate("document.documentElement.scrollWidth - window.innerWidth")
        assert overflow <= 0
        top = page.screenshot()
        full = page.screenshot(full_page=True)
        _keep(top, f"{any_report.parent.name}-top.png")
        _keep(full, f"{any_report.parent.name}-full.png")
        assert _pixel_std(top) > MIN_PIXEL_STD
        assert _pixel_std(full) > MIN_PIXEL_STD
    finally:
        page.context.close()


def test_report_prints(browser, any_report, tmp_path):
    page, errors, failed, _ = _open(browser, any_report)
    try:
        page.emulate_media(media="print")
        assert page.evaluate("getComputedStyle(document.querySelector('nav')).display") == "none"
        page.set_viewport_size(A4_CSS_PX)  # the printable width of an A4 page
        assert page.evaluate("document.documentElement.scrollWidth - window.innerWidth") <= 0
        shot = page.screenshot()
        _keep(shot, f"{any_report.parent.name}-print.png")
        assert _pixel_std(shot) > MIN_PIXEL_STD
        pdf = page.pdf(format="A4", print_background=True)
        assert pdf.startswith(b"%PDF") and pdf.count(b"/Type /Page") > 4
        assert errors == [] and failed == []
    finally:
        page.context.close()


def test_a_report_without_stages_is_not_blank(browser, tmp_path):
    path = tmp_path / "empty.html"
    path.write_text(R.render_report({"stages": {"mapping": "skipped: no mapping images"}}))
    page, errors, failed, external = _open(browser, path)
    try:
        assert errors == [] and failed == [] and external == []
        assert _pixel_std(page.screenshot()) > MIN_PIXEL_STD
        assert "skipped: no mapping images" in page.inner_text("#mapping")
    finally:
        page.context.close()


def test_chromium_is_the_debian_one():
    if not CHROMIUM.is_file():
        pytest.skip(f"chromium not found at {CHROMIUM}")
    assert shutil.which(str(CHROMIUM)) is not None
