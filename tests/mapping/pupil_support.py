"""Rendered tape pictures for the pupil tests and ``benchmarks/bench_pupil.py``.

Whole frames by ``measure.synth`` (the renderer traces rays from the offset pupil to the
rim cylinder: an independent truth), half the D1's resolution, raw-like noise, then the
pipeline's geometry and edge steps; the fit gets what a manifest without the offset gives.
"""

from __future__ import annotations

import dataclasses

import numpy as np

R_NOMINAL_MM = 525.0
SQUARE_NOMINAL_DEG = 2.0


def camera(seed: int = 0):
    from measure import synth

    rng = np.random.default_rng(seed + 1000)
    return dataclasses.replace(synth.D1_CAMERA, width_px=1000, height_px=656,
                               pixel_pitch_mm=2 * synth.D1_CAMERA.pixel_pitch_mm,
                               centre_offset_px=tuple(rng.uniform(-3, 3, 2)),
                               roll_deg=float(rng.uniform(-2, 2)), capture="dng",
                               supersample=2)


def rendered_sets(*, pupil_mm: float, pans_deg, seed: int = 0, alpha: float = 0.46,
                  f_mm: float = 7.0, table_error_mm: float = 0.0, tape_scale_error: float = 0.0,
                  pupil_walk_mm: float = 0.0, tilt_deg: float = 0.0):
    """Green EdgeSets of one rendered picture per pan, where each picture ends along its
    tape line (as the pipeline gives the fit), and the truth (lens, camera, scene)."""
    from measure import synth
    from measure.ingest.decode import Plane
    from measure.mapping import edges as edg
    from measure.mapping import geometry
    from measure.pipeline import picture_extent

    rng = np.random.default_rng(seed)
    cam = camera(seed)
    lens = synth.Lens(f_mm=f_mm, alpha=alpha, field_stop_deg=95.0)
    scene = synth.Scene(phase_deg=float(rng.uniform(-2, 2)), pupil_offset_mm=pupil_mm,
                        pupil_walk_mm=pupil_walk_mm, tilt_deg=tilt_deg,
                        pupil_in_manifest=False)
    scene = synth.rig_errors(scene, table_error_mm=table_error_mm,
                             tape_scale_error=tape_scale_error)
    sets, extents = [], []
    for i, pan in enumerate(pans_deg):
        g = synth.render_linear("mapping", lens, cam, scene, channels=("green",),
                                pan_deg=float(pan))["green"]
        v = g / np.nanmax(g) * 0.7
        v = v + rng.normal(0, 1, v.shape) * np.sqrt(1e-6 + 2e-5 * np.clip(v, 0, None))
        plane = Plane(data=v.astype(np.float32), valid=None, x0_px=0.0, y0_px=0.0,
                      step_px=1.0)
        geo = geometry.find_geometry(plane, width_px=cam.width_px, height_px=cam.height_px)
        sets.append(edg.find_edges(plane, geo, image=f"mapping/m{i:02d}.dng", channel="green"))
        extents.append(picture_extent(geo, sets[-1]))
    return sets, extents, (lens, cam, scene)


def fit_unknown_offset(sets, extents, pans_deg, cam, *, seed: int = 0, known_pans: bool = True,
                       rig=None):
    """fit_mapping as the pipeline runs it for a manifest that gives no offset."""
    from measure.mapping.posterior import IMAGE_SYSTEMATIC, RigPriors, fit_mapping
    from measure.session import load_protocol

    if rig is None:
        p = load_protocol("kumler-bauer-2000")
        rig = RigPriors(pupil_offset_sd_mm=p.pupil_offset_prior_mm,
                        tape_scale_sd=p.tape_scale_tolerance,
                        table_diameter_sd_mm=p.table_diameter_tolerance_mm,
                        tilt_sd_deg=p.tilt_tolerance_deg, pupil_offset_given=False)
    return fit_mapping(sets, pixel_pitch_mm=cam.pixel_pitch_mm, table_radius_mm=R_NOMINAL_MM,
                       square_deg=SQUARE_NOMINAL_DEG, pupil_offset_mm=0.0,
                       rotations_deg=list(pans_deg) if known_pans else None, seed=seed,
                       systematic=IMAGE_SYSTEMATIC, rig=rig, picture_extent_px=extents)


def errors(post, lens, scene) -> dict:
    """Errors and 95 % coverage of α, f and the offset against the renderer's truth."""
    b = post.block
    out = {}
    for key, truth in (("alpha", lens.alpha), ("focal_length_mm", lens.f_mm),
                       ("pupil_offset_mm", scene.pupil_offset_mm)):
        e = b[key]
        out[key] = dict(value=e["value"], err=e["value"] - truth,
                        covers=e["ci95"][0] <= truth <= e["ci95"][1],
                        width=e["ci95"][1] - e["ci95"][0])
    return out
