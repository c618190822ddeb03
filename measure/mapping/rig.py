"""The rig's tolerances: the priors of the quantities a real round table does not fix.

A lab rarely knows a fisheye's entrance pupil to a few millimetres, a printed tape's scale
to better than a few tenths of a percent, or a camera's tilt off horizontal to better than
half a degree. :class:`RigPriors` states those tolerances (from the protocol, or the
manifest's ``[setup]``); the posterior samples the pupil offset d and the square's scale s
with them (:class:`~measure.mapping.likelihood.Nuisances`), so that α and f are
marginalised over what the pictures do not measure:

- **pupil offset** d: panned pictures measure it (the pans are a ruler in true angle that
  the tape's squares are not); one unpanned picture only weakly (the shape of θ(φ)).
- **square scale** s (tape print scale and table diameter: a tape printed for a table of
  diameter D, on a table D + δD, has squares of Δ·(1 + s_print)·D/(D + δD)): panned
  pictures measure it; for one picture it is exactly the direction (f, α) → (f, α)·(1 + s)
  of the mapping family, so the prior alone bounds it.
- **table diameter** also scales d (the geometry depends on d/R only).
- **pupil walk** w (non-central fisheyes: the ray at field angle θ leaves from
  d + w·(1 − cos θ) ahead of the centre): considered only where d is sampled and two or
  more known pans measure the field-angle dependence; kept only where the evidence of the
  edges supports it (:func:`measure.mapping.start.walk_evidence`), prior N(0, 5²) mm
  (:data:`PUPIL_WALK_PRIOR_MM`).
- **tilt** τ off horizontal: the tape then crosses the picture off the centre; the edges'
  positions along the line move by order τ², so it is not sampled: its effect is computed
  (:func:`tilt_effect`) and stated in the error budget.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from measure.mapping.likelihood import Nuisances
from measure.model import radius, radius_derivative

__all__ = ["PUPIL_WALK_PRIOR_MM", "RigPriors", "budget_rows", "nuisances", "tilt_effect",
           "tilted_positions"]

#: sd (mm) of the walk's prior, centred 0 (protocols/kumler-bauer-2000.toml, docs/method.md):
#: a fisheye's entrance pupil moves forward with field angle by millimetres between the
#: axis and 90° (the caustic of a non-central lens), so 5 mm puts ±10 mm at 2σ without
#: excluding a backward walk. The prior's width enters the evidence as the Occam factor
#: ln(σ/s): a wider prior asks the data for a larger Δχ² before the term is kept.
PUPIL_WALK_PRIOR_MM = 5.0


@dataclass(frozen=True)
class RigPriors:
    """Standard deviations of the rig's Gaussian priors (0: taken as exact).

    Attributes
    ----------
    pupil_offset_sd_mm : float
        About the given ``pupil_offset_mm`` (the manifest's tolerance, or the protocol's
        wide prior where the manifest gives no offset).
    tape_scale_sd : float
        Relative print scale of the tape's squares.
    table_diameter_sd_mm : float
        Table diameter, mm.
    tilt_sd_deg : float
        The camera's tilt off horizontal, degrees (budget only).
    pupil_offset_given : bool
        False where the manifest gives no offset (the report then says so).
    pupil_walk_sd_mm : float
        sd of the walk's prior about 0 (0: never fitted). Considered only where the offset
        is sampled and two or more known pans are given; kept where the evidence says so.
    """

    pupil_offset_sd_mm: float = 0.0
    tape_scale_sd: float = 0.0
    table_diameter_sd_mm: float = 0.0
    tilt_sd_deg: float = 0.0
    pupil_offset_given: bool = True
    pupil_walk_sd_mm: float = PUPIL_WALK_PRIOR_MM

    def square_scale_sd(self, table_radius_mm: float) -> float:
        """sd of the square's relative scale: print scale and table diameter together."""
        return math.hypot(self.tape_scale_sd, self.table_diameter_sd_mm / (2 * table_radius_mm))

    def as_block(self) -> dict:
        return {"pupil_offset_sd_mm": self.pupil_offset_sd_mm,
                "pupil_offset_given": self.pupil_offset_given,
                "tape_scale_sd": self.tape_scale_sd,
                "table_diameter_sd_mm": self.table_diameter_sd_mm,
                "tilt_sd_deg": self.tilt_sd_deg, "pupil_walk_sd_mm": self.pupil_walk_sd_mm}


def nuisances(rig: RigPriors, pupil_offset_mm: float, table_radius_mm: float, *,
              sample_scale: bool = True, walk: bool = False) -> Nuisances:
    """The sampled nuisances the priors call for (none for an exact rig); the scale only
    where ``sample_scale`` (pictures of two or more known pans measure it), the pupil's
    walk only where ``walk`` (and its prior and the offset's are not 0)."""
    sd_s = rig.square_scale_sd(table_radius_mm) if sample_scale else 0.0
    pupil = ((float(pupil_offset_mm), float(rig.pupil_offset_sd_mm))
             if rig.pupil_offset_sd_mm > 0 else None)
    return Nuisances(
        pupil_prior_mm=pupil, scale_sd=sd_s if sd_s > 0 else None,
        walk_prior_mm=((0.0, float(rig.pupil_walk_sd_mm))
                       if walk and pupil is not None and rig.pupil_walk_sd_mm > 0 else None))


def tilted_positions(theta_h, f_px, alpha, tilt_rad):
    """Along-line position (px, about the centre) of rim points at signed horizontal angle
    ``theta_h`` seen by a camera tilted by ``tilt_rad``: the image point's component along
    the tape line, r(θ)·sin θ_h / sin θ with cos θ = cos θ_h·cos τ."""
    th_h = np.asarray(theta_h, float)
    cos_t = np.clip(np.cos(th_h) * math.cos(tilt_rad), -1.0, 1.0)
    th = np.arccos(cos_t)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(np.abs(th) > 1e-12, np.sin(th_h) / np.sin(th), 1.0)
    return np.asarray(radius(th, f_px, alpha)) * ratio


def tilt_effect(theta_h, img, sigma_px, f_px: float, alpha: float, tilt_deg: float):
    """What a tilt of ``tilt_deg`` does to the fitted (f, α): (relative f, α) shifts.

    The edges' positions under the tilt minus those of a level camera, fitted by weighted
    least squares in the linearised model (f, α, and per image its centre and phase).

    Examples
    --------
    >>> th = np.radians(np.arange(-94, 95, 2.0))
    >>> df, da = tilt_effect(th, np.zeros(th.size, int), np.full(th.size, 0.02), 680.0, 0.46,
    ...                      0.5)
    >>> abs(df) < 1e-3 and abs(da) < 1e-3
    True
    """
    th = np.asarray(theta_h, float)
    img = np.asarray(img, int)
    n_img = int(img.max()) + 1 if img.size else 0
    if th.size < 4 or tilt_deg == 0:
        return 0.0, 0.0
    r0 = np.asarray(radius(th, f_px, alpha))
    ds = -(tilted_positions(th, f_px, alpha, math.radians(tilt_deg)) - r0)   # s = s_c − x
    eps = 1e-6
    cols = [-r0 / f_px,
            -(np.asarray(radius(th, f_px, alpha + eps)) - np.asarray(radius(th, f_px, alpha - eps)))
            / (2 * eps)]
    slope = -np.asarray(radius_derivative(th, f_px, alpha))
    for j in range(n_img):
        cols.append((img == j).astype(float))
        cols.append(slope * (img == j))
    a = np.column_stack(cols) / np.asarray(sigma_px, float)[:, None]
    b = ds / np.asarray(sigma_px, float)
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    return float(sol[0] / f_px), float(sol[1])


def _explained_sd(y, x) -> float:
    """The part of y's posterior sd that x explains, signed by their correlation
    (cov(y, x) / sd(x))."""
    sx = float(np.std(x))
    return float(np.cov(y, x)[0, 1] / sx) if sx > 0 else 0.0


def budget_rows(*, alpha, f_mm, pupil, scale, rig: RigPriors, table_radius_mm: float,
                tilt: tuple[float, float], walk=None) -> list[dict]:
    """The error budget: each rig source, its prior and posterior size, its share of the
    posterior sd of α and f (relative). ``pupil``/``scale``/``walk``: their draws or None
    (exact, or for the walk: not kept)."""
    rows = []
    f_rel = f_mm / float(np.median(f_mm))
    if pupil is not None:
        rows.append(dict(source="pupil offset", unit="mm", prior_sd=rig.pupil_offset_sd_mm,
                         posterior_sd=float(np.std(pupil)), alpha=_explained_sd(alpha, pupil),
                         f_rel=_explained_sd(f_rel, pupil)))
    if walk is not None:
        rows.append(dict(source="pupil walk with field angle", unit="mm",
                         prior_sd=rig.pupil_walk_sd_mm, posterior_sd=float(np.std(walk)),
                         alpha=_explained_sd(alpha, walk), f_rel=_explained_sd(f_rel, walk)))
    if scale is not None:
        sd_tot = rig.square_scale_sd(table_radius_mm)
        a_s, f_s = _explained_sd(alpha, scale), _explained_sd(f_rel, scale)
        post = float(np.std(scale))
        for name, unit, sd, share, post_sd in (
                ("tape print scale", "relative", rig.tape_scale_sd,
                 rig.tape_scale_sd / sd_tot, post),
                ("table diameter", "mm", rig.table_diameter_sd_mm,
                 rig.table_diameter_sd_mm / (2 * table_radius_mm) / sd_tot,
                 post * 2 * table_radius_mm)):
            if sd > 0:   # the squares' scale measures both at once: its sd, in each unit
                rows.append(dict(source=name, unit=unit, prior_sd=sd, posterior_sd=post_sd,
                                 alpha=a_s * share, f_rel=f_s * share))
    if rig.tilt_sd_deg > 0:
        rows.append(dict(source="tilt off horizontal", unit="deg", prior_sd=rig.tilt_sd_deg,
                         posterior_sd=rig.tilt_sd_deg, alpha=tilt[1], f_rel=tilt[0]))
    return rows

#: The protocol advice (docs/method.md), from the model: the pictures that pin the
#: offset to ±1 mm (benchmarks/bench_pupil.py --advice).
PANS_FOR_1MM = "three tape pictures panned by −30°, 0° and +30°"
