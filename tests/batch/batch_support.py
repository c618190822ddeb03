"""Helpers of the batch tests: small rendered units, `measure run`, comparable results.

Raw (DNG) sessions of 500 × 328 px, one checker-tape image and three wall images, no
bracket: a few seconds each to render and to measure. The lens has a field stop at 95°
and a gentle falloff (RI 0.95 / 0.91 / 0.90 at 80 / 88 / 90°), so that the relative
illumination at 88° is measured to about ±0.7 points (95 %) and α to about ±0.0035.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

MODEL = "Test 8mm f/2.8"
ALPHA = 0.46
KNOTS = ((0.0, 1.0), (40.0, 0.994), (60.0, 0.98), (80.0, 0.95), (88.0, 0.91), (90.0, 0.90),
         (96.0, 0.87))


def render_unit(folder: Path, *, serial: str, seed: int, alpha: float = ALPHA,
                ri88: float = 0.91, f_number: float = 5.6) -> Path:
    """Render one unit's session with the public renderer and give it its serial."""
    from measure.synth import D1_CAMERA, Lens, Scene, make_session

    knots = tuple((a, ri88 if a == 88.0 else v) for a, v in KNOTS)
    lens = Lens(name=MODEL, f_mm=7.958, alpha=alpha, field_stop_deg=95.0, f_number=f_number,
                illumination_knots=knots)
    camera = replace(D1_CAMERA, width_px=500, height_px=328, pixel_pitch_mm=0.0472,
                     capture="dng")
    manifest = make_session(folder, lens=lens, camera=camera, scene=Scene(), bracket=False,
                            mapping_pans_deg=(0.0,), illumination_pans_deg=(-40.0, 0.0, 40.0),
                            seed=seed, name=f"unit-{serial}")
    text = manifest.read_text(encoding="utf-8")
    manifest.write_text(text.replace("[lens]\n", f'[lens]\nserial = "{serial}"\n', 1),
                        encoding="utf-8")
    return folder


def measure_run(session: Path, out: Path) -> dict:
    """``measure run SESSION --out OUT`` as a user types it; its results.json."""
    proc = subprocess.run([sys.executable, "-m", "measure.cli", "run", str(session),
                           "--out", str(out), "--quiet"], capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr
    return json.loads((out / "results.json").read_text())


def comparable(results: dict) -> dict:
    """results.json without what differs between two runs of one session: timings, date."""
    doc = json.loads(json.dumps(results))
    doc.pop("timings_s", None)
    doc["session"].pop("created", None)
    return doc
