"""Twelve rendered units of one lens model, two made different (α + 0.01 on SN-03, RI at
88° 3 points lower on SN-08): batch.html flags exactly those two, and the page holds up
in headless Chromium (offline, no console error, not blank). MEASURE_SCREENSHOTS=DIR
keeps the screenshots."""

from __future__ import annotations

import io
import os
import re
from pathlib import Path

import numpy as np
import pytest
from batch_support import ALPHA, render_unit

import measure
from measure.batch.units import compare_units

pytestmark = [pytest.mark.slow, pytest.mark.timeout(2400)]  # minutes on a loaded machine

CHROMIUM = Path(os.environ.get("MEASURE_CHROMIUM", "/usr/bin/chromium"))
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]
ODD = {"SN-03": {"alpha": ALPHA + 0.01}, "SN-08": {"ri88": 0.91 - 0.03}}


@pytest.fixture(scope="module")
def twelve(tmp_path_factory):
    """The 12 units rendered and measured as one batch on a 2-worker LocalCluster."""
    root = tmp_path_factory.mktemp("twelve")
    for i in range(1, 13):
        serial = f"SN-{i:02d}"
        render_unit(root / "sessions" / serial, serial=serial, seed=100 + i,
                    **ODD.get(serial, {}))
    out = root / "batch"
    frame = measure.batch(str(root / "sessions" / "SN-*"), out=out, workers=2)
    return frame, out


def test_twelve_units_two_flagged_exactly(twelve):
    frame, out = twelve
    assert list(frame["unit"]) == [f"SN-{i:02d}" for i in range(1, 13)]
    assert set(frame["status"]) == {"ok"}
    (group,) = compare_units(frame)
    assert set(group.flagged_units) == {"SN-03", "SN-08"}
    flagged = {(f.unit, f.quantity) for f in group.flags}
    assert ("SN-03", "alpha") in flagged and ("SN-08", "ri_88") in flagged
    assert {q for u, q in flagged if u == "SN-08"} == {"ri_88"}
    d_alpha = next(f.difference for f in group.flags if (f.unit, f.quantity) == ("SN-03",
                                                                                "alpha"))
    assert d_alpha == pytest.approx(0.01, abs=0.002)
    page = (out / "batch.html").read_text()
    assert re.findall(r"<tr class=flagged><td class=u>([^<]+) ⚑", page) == ["SN-03", "SN-08"]
    assert "Differ from the rest: SN-03, SN-08." in page


def _pixel_std(png: bytes) -> float:
    from PIL import Image

    return float(np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=float).std())


@pytest.mark.browser
def test_batch_page_in_headless_chromium(twelve):
    if not CHROMIUM.is_file():
        pytest.skip(f"chromium not found at {CHROMIUM} (.ci/run installs Debian's chromium)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright not installed")
    _, out = twelve
    errors, external = [], []
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=ARGS)
        try:
            ctx = browser.new_context(offline=True, viewport={"width": 1366, "height": 768})
            page = ctx.new_page()
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.route("**/*", lambda r: r.continue_() if r.request.url.startswith(
                ("file:", "data:")) else (external.append(r.request.url), r.abort()))
            page.goto((out / "batch.html").as_uri(), wait_until="load")
            top = page.screenshot()
            full = page.screenshot(full_page=True)
            flagged_rows = page.locator("tr.flagged").count()
            scroll_w = page.evaluate("document.documentElement.scrollWidth")
        finally:
            browser.close()
    assert errors == [] and external == []
    assert flagged_rows == 2
    assert scroll_w <= 1366  # no sideways scrolling on a laptop
    assert _pixel_std(top) > 8.0 and _pixel_std(full) > 8.0
    keep = os.environ.get("MEASURE_SCREENSHOTS")
    if keep:
        Path(keep).mkdir(parents=True, exist_ok=True)
        (Path(keep) / "batch-12-units-top.png").write_bytes(top)
        (Path(keep) / "batch-12-units-full.png").write_bytes(full)
        for name in ("batch.html", "batch.parquet"):
            (Path(keep) / f"batch-12-units-{name}").write_bytes((out / name).read_bytes())
