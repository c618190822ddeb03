"""The sessions the export tests render and measure (the fixtures are in conftest.py).

Session A: the paper's Coastal Optical 4.88 mm (α = 0.46, field stop 92.5°) at f/5.2 on a
small 500 × 328 raw frame (35.4 µm pitch: the whole horizon fits, so the measured field
passes 90°). Session B: the same lens at f/8 (a steeper made-up falloff), its mapping
reused from A's results.json, for the several-apertures lensfun entry.
"""

from __future__ import annotations

from dataclasses import replace

WIDTH, HEIGHT, PITCH_MM = 500, 328, 0.0354
LENS_KEY, F_NUMBER = "coastal-4.88mm", 5.2
PANS = (-50.0, -25.0, 0.0, 25.0, 50.0)


def camera():
    from measure.synth import D1_CAMERA

    return replace(D1_CAMERA, width_px=WIDTH, height_px=HEIGHT, pixel_pitch_mm=PITCH_MM,
                   capture="dng", supersample=2, centre_offset_px=(1.7, -1.2))


def lens_a():
    from measure.synth import paper_lens

    return paper_lens(LENS_KEY, F_NUMBER)


def lens_b():
    return replace(lens_a(), f_number=8.0,
                   illumination_knots=((0.0, 1.0), (40.0, 0.97), (60.0, 0.9), (80.0, 0.82),
                                       (88.0, 0.78), (90.0, 0.77), (96.0, 0.7)))


