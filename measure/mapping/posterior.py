"""The mapping posterior: f and α (and the nuisances) from sub-pixel checker-tape edges.

:func:`fit_mapping` reads like the method (docs/method.md), one step per module:

1. index every image's edges to table azimuth φ₀ + Δ·k  (:mod:`~measure.mapping.indexing`)
2. a joint robust least-squares start and its covariance  (:mod:`~measure.mapping.start`)
3. the log-posterior, vectorised over walkers, f and the centres in closed form
   (:mod:`~measure.mapping.likelihood`)
4. emcee from that start until ≥ 50 autocorrelation times  (:mod:`~measure.mapping.sampler`)
5. draws, the edges table, the quality gate, the results block  (:mod:`~measure.mapping.summary`)
6. lateral colour from the red and blue edges  (:mod:`~measure.mapping.lateral`)

The forward model is :mod:`~measure.mapping.forward`.

Statistics. The parameters are f, α, the centre s_c,i of every image along its line, the
phase of every image (one φ₀ when the pans are known, plus a free phase for every image
whose pan is unknown), and a noise scale λ that multiplies the edges' ``sigma_px``. Given
(α, phases, λ) the model is linear in (f, s_c,1..n), so those are integrated out inside the
likelihood (closed form, O(N)); emcee samples only (α, phases, log λ), and f, s_c are drawn
afterwards from their exact Gaussian conditional. See :func:`fit_mapping` for the priors.

Two properties of the model worth knowing when reading the intervals:

- Near α = 0 the edges measure α·|α| (r = fθ·(1 − α|α|θ²/6 + …)), so α itself is only
  known to about the square root of that precision (±0.003 at 0.02 px noise, one image);
  the interval says so and stays honest, but the 0.002 target cannot be met there.
- With the pupil at the table's centre and α = 0, equal squares cannot tell the centre
  s_c from the pattern phase; the weak prior on s_c (``centre_prior_px``) keeps that
  direction proper.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from measure.errors import ManifestError, NotConverged, StageError
from measure.mapping.forward import (
    ALPHA_BOUNDS,
    Geometry,
    SyntheticEdgeSet,
    edge_positions_px,
    signed_theta,
    synthetic_edge_sets,
)
from measure.mapping.indexing import (
    MATCH_TOLERANCE_SQUARES,
    index_edges,
    index_images,
    phase_layout,
    share_known_pans,
)
from measure.mapping.lateral import add_lateral_color, lateral_color
from measure.mapping.likelihood import (
    LOG_NOISE_PRIOR_SD,
    OUTLIER_FRACTION,
    OUTLIER_WIDTH_SQUARES,
    EdgeLikelihood,
    near_stop_sigma,
)
from measure.mapping.rig import RigPriors, nuisances
from measure.mapping.sampler import MIN_TAU_MULTIPLE, run_sampler
from measure.mapping.start import least_squares_start, stray_widths, walk_evidence
from measure.mapping.summary import (
    MAX_RMS_SQUARES,
    MappingPosterior,
    convolve_pupil_systematic,
    convolve_scale,
    draw_samples,
    edges_table,
    field_reach,
    quality_gate,
    results_block,
    rig_summary,
)

__all__ = ["ALPHA_BOUNDS", "CENTRE_PRIOR_PX", "IMAGE_SYSTEMATIC", "LOG_NOISE_PRIOR_SD",
           "MATCH_TOLERANCE_SQUARES", "MAX_RMS_SQUARES", "MIN_TAU_MULTIPLE", "OUTLIER_FRACTION",
           "OUTLIER_WIDTH_SQUARES", "MappingPosterior", "RigPriors", "SyntheticEdgeSet",
           "edge_positions_px", "fit_mapping", "index_edges", "lateral_color", "signed_theta",
           "synthetic_edge_sets"]

CENTRE_PRIOR_PX = 10.0             # s_c ~ N(0, 10²): the origin is near the image centre
#: The pupil's walk is kept where the Laplace evidence favours it by more than this
#: (ln B; :func:`measure.mapping.start.walk_evidence`). 0: by the evidence alone (equal
#: prior odds).
WALK_MIN_LOG_BAYES = 0.0

#: Type-B standard uncertainties of a mapping measured on pictures: (relative in f, in α).
#: The rms errors of the pipeline on the rendered sessions of benchmarks/sweep_sessions.py
#: (43 cases, lenses α −0.3…0.7, stops 90–110°, JPEG/TIFF/DNG/film scan, rolls, offsets,
#: cuts): f 0.0049 %, α 2.3e-4 (α ≈ 0 excluded, where α is known to ±0.003 anyway), where
#: the posterior alone covered the truth in 95 % intervals for 82 % (f) and 84 % (α) of
#: them; edge positions on real pixels carry PSF-, JPEG- and footprint-dependent biases of
#: a few thousandths of a pixel that the per-edge noise does not describe.
#: The third term: the pupil offset's (mm), where it is sampled. On the rendered tape
#: pictures of benchmarks/bench_pupil.py (seeds 0–2, offsets −15…+15 mm, 21 fits of three
#: pans and 21 of one picture) d's rms error was 0.200 and 0.221 mm (mean −0.10 mm) where
#: the posterior alone gave 0.107 and 0.185 mm: the rest, 0.169 and 0.121 mm, rounds to
#: this 0.15 mm. (Before the edges took the falloff's knee into account
#: (``edges.falloff_knee``) the rims' last edges sat up to 0.05 px inward, d's error was
#: 0.26 mm rms, mean −0.19, and this term 0.25 mm.) Checked on cases it was not set on
#: (seeds 3–5, offsets ±2.5, ±7.5, ±12.5 mm, 36 fits): α, f and d held in 94, 92 and 92 %.
#: The fourth: the pupil walk's (mm), where it is considered. On the same renders with no
#: walk (seeds 0–2, offsets −15…+15 mm, 21 fits of three pans) the walk's Gauss–Newton
#: estimate was −0.32 mm on average, 0.47 mm rms, at a stated sd of 0.30 mm: the rest,
#: 0.36 mm, rounded up to 0.4, is the bias the rim's last edges put on it (renders with
#: walks of 3–10 mm, seeds 0–1: about 0.3 mm). It enters the walk's evidence
#: (``start.walk_evidence``) and, where the walk is kept, its draws (carried into d, α, f).
IMAGE_SYSTEMATIC = (4.9e-5, 2.3e-4, 0.15, 0.4)


# ----------------------------------------------------------------------------- public API
def _validate(pixel_pitch_mm, table_radius_mm, square_deg, pupil_offset_mm, rotations, n):
    if not (np.isfinite(pixel_pitch_mm) and pixel_pitch_mm > 0):
        raise ManifestError(f"camera.pixel_pitch_mm must be > 0 (got {pixel_pitch_mm})")
    if not (np.isfinite(table_radius_mm) and table_radius_mm > 0):
        raise ManifestError(f"protocol table_diameter_m must be > 0 (radius {table_radius_mm} mm)")
    if not (np.isfinite(square_deg) and 0 < square_deg <= 30):
        raise ManifestError(f"protocol square_deg must be in (0, 30] (got {square_deg})")
    if not (np.isfinite(pupil_offset_mm) and abs(pupil_offset_mm) < 0.5 * table_radius_mm):
        raise ManifestError("setup.pupil_offset_mm must be finite and under half the table "
                            f"radius (got {pupil_offset_mm})")
    if rotations is not None:
        if len(rotations) != n:
            raise ManifestError(f"mapping rotation_deg: {len(rotations)} values for {n} images")
        for r in rotations:
            if r is not None and not np.isfinite(r):
                raise ManifestError(f"mapping rotation_deg must be finite (got {r})")



def _stack(per, extents=None):
    """All indexed edges as one problem: positions, sigmas, labels, image index (with
    ``extents``, the sigmas of edges next to the picture's ends get their floor)."""
    extents = extents or [None] * len(per)
    y = np.concatenate([p["s"][p["ok"]] for p in per])
    sig = np.concatenate([near_stop_sigma(p["s"][p["ok"]], p["sg"][p["ok"]], ext)
                          for p, ext in zip(per, extents, strict=True)])
    kk = np.concatenate([p["k"][p["ok"]] for p in per])
    img = np.concatenate([np.full(int(p["ok"].sum()), j) for j, p in enumerate(per)])
    return y, sig, kk, img


def _choose_walk(per, data, lay, nuis, start, geo, rig_p: RigPriors, *, n_panned: int,
                 mode: str, centre_prior_px, pupil_offset_mm: float, systematic_mm: float):
    """The pupil's walk: considered where the offset is sampled and two or more known pans
    measure its field-angle dependence; kept where the evidence supports it (``mode``
    "auto"), always ("on") or never ("off"). Returns (nuisances, start, record)."""
    if mode not in ("auto", "on", "off"):
        raise ManifestError(f"fit_mapping pupil_walk must be 'auto', 'on' or 'off' (got {mode!r})")
    why = ("the walk is off" if mode == "off" or rig_p.pupil_walk_sd_mm <= 0 else
           "the pupil offset is taken as exact" if nuis.pupil_prior_mm is None else
           "fewer than two known pans: not fitted (one picture measures the walk, but with "
           "it the offset only to ±2–3 mm, and its rim bias is not calibrated there)"
           if n_panned < 2 else None)
    if why is not None:
        return nuis, start, {"kept": False, "considered": False, "reason": why}
    nuis_w = nuisances(rig_p, pupil_offset_mm, geo.table_radius_mm, sample_scale=n_panned >= 2,
                       walk=True)
    start_w = least_squares_start(per, data, lay, nuis_w, geo, centre_prior_px=centre_prior_px)
    ev = walk_evidence(start, start_w, data, lay, nuis, nuis_w, geo,
                       centre_prior_px=centre_prior_px, systematic_mm=systematic_mm)
    lnb = ev["log_bayes_factor_typeb"]
    kept = mode == "on" or (math.isfinite(lnb) and lnb > WALK_MIN_LOG_BAYES)
    record = {"kept": bool(kept), "considered": True, "criterion": "laplace_evidence",
              "threshold_log_bayes": WALK_MIN_LOG_BAYES, "mode": mode,
              "prior_sd_mm": float(rig_p.pupil_walk_sd_mm),
              **{k: (int(v) if k == "edges" else float(v) if math.isfinite(v) else None)
                 for k, v in ev.items()}}
    return (nuis_w, start_w, record) if kept else (nuis, start, record)


def _draws(problem, flat, nuis, rig_p: RigPriors, *, seed: int, systematic, pixel_pitch_mm,
           phase_names, table_radius_mm: float):
    """The posterior draws with every Type-B term convolved in: the images' (f, α), the
    pupil offset's and walk's where sampled, and the squares' scale where it was not
    sampled. Returns (draws, the scale's prior draws or None)."""
    dr = draw_samples(problem, flat, seed=seed, systematic=systematic,
                      pixel_pitch_mm=pixel_pitch_mm, phase_names=phase_names)
    if problem.i_d is not None and len(systematic) > 2:
        dr = convolve_pupil_systematic(dr, problem.i_d, float(systematic[2]), seed=seed)
    if problem.i_w is not None and len(systematic) > 3:
        dr = convolve_pupil_systematic(dr, problem.i_w, float(systematic[3]), seed=seed + 1,
                                       name="pupil_walk_mm", carry=problem.i_d)
    scale_draws = None
    if nuis.scale_sd is None and rig_p.square_scale_sd(table_radius_mm) > 0:
        dr, scale_draws = convolve_scale(dr, rig_p.square_scale_sd(table_radius_mm), seed=seed)
    return dr, scale_draws


def fit_mapping(edge_sets: Sequence[Any], *, pixel_pitch_mm: float, table_radius_mm: float,
                square_deg: float, pupil_offset_mm: float = 0.0,
                rotations_deg: Sequence[float | None] | None = None, seed: int = 0,
                angles_deg: Sequence[float] = (80.0, 88.0, 90.0), n_steps: int = 80,
                n_burn: int = 60, max_steps: int = 4000, n_walkers: int | None = None,
                red_sets: Sequence[Any] | None = None, blue_sets: Sequence[Any] | None = None,
                centre_prior_px: float | None = CENTRE_PRIOR_PX,
                field_reach_deg: float | None = None,
                picture_extent_px: Sequence[tuple[float, float] | None] | None = None,
                require_converged: bool = False,
                systematic: tuple[float, float] = (0.0, 0.0),
                rig: RigPriors | None = None, pupil_walk: str = "auto") -> MappingPosterior:
    """The posterior of (f, α) from the checker-tape edges of one or more images.

    Parameters
    ----------
    edge_sets : sequence of EdgeSet
        One per image (fields image, channel, origin_x_px, origin_y_px, roll_rad,
        s_px (N,), sigma_px (N,), polarity (N,), contrast (N,)).
    pixel_pitch_mm : float
        Sensor pixel pitch, mm.
    table_radius_mm : float
        Radius of the table (its rim carries the tape), mm.
    square_deg : float
        Table azimuth spanned by one square, degrees.
    pupil_offset_mm : float
        Entrance pupil ahead of the table's centre along the axis, mm.
    rotations_deg : sequence of (float or None), optional
        Pan of each image (positive to the camera's left); None = unknown. Images with
        known pans share one pattern phase φ₀ (pans taken as exact); every image of
        unknown pan gets its own phase.
    seed : int
        Seeds the sampler and the draws of f, s_c.
    angles_deg : sequence of float
        Field angles of ``lateral_color_mm``.
    n_steps, n_burn, max_steps, n_walkers : int
        Production chunk, burn-in, longest production chain, ensemble size (default
        max(16, 4·ndim)). Production grows until it is ≥ 50 τ or ``max_steps`` long.
        80 steps: on ``measure bench`` (3 sessions) 160 and 400 gave the same α error and
        an interval width within 1–2 % of a 1000-step chain's, for 14 % more stage time.
    red_sets, blue_sets : sequence of EdgeSet, optional
        The same images' red and blue edges: fills ``lateral_color_mm``.
    centre_prior_px : float or None
        Standard deviation (px) of the Gaussian prior of each s_c about the EdgeSet's
        origin (None: flat). Needed near α = 0 where, with the pupil at the table's
        centre, equal squares cannot tell the centre from the phase.
    field_reach_deg : float, optional
        The largest field angle the picture shows (e.g. from the image circle). Given,
        it decides which angles get a value (compression_90.square, lateral_color_mm);
        otherwise they are given where the used edges come within one square of them.
    picture_extent_px : sequence of (s_lo, s_hi) or None, optional
        Per image, where the picture ends along the tape line (the field stop or the
        frame, whichever comes first), in the EdgeSet's s coordinates. Given, the field
        reach is the largest field angle of these ends under the fitted model (the
        picture's own reach, not that of the last edge found) unless ``field_reach_deg``
        is given too.
    systematic : (float, float[, float])
        Type-B standard uncertainties (relative in f, absolute in α[, the pupil offset in
        mm where it is sampled, carried into α and f along their posterior correlation
        with it]) convolved into the
        posterior draws: what the edges of real pictures carry beyond their noise (see
        :data:`IMAGE_SYSTEMATIC`). The pipeline passes that; edge lists drawn from the model
        itself have none (the default).
    require_converged : bool
        Raise :class:`NotConverged` instead of returning ``converged=False``.
    rig : RigPriors, optional
        The rig's tolerances (:mod:`measure.mapping.rig`): the pupil offset (about
        ``pupil_offset_mm``) and the squares' scale are then sampled with their priors and
        α, f marginalised over them; the block gains ``pupil_offset_mm``,
        ``square_scale``, ``rig`` and the error ``budget``. None: the rig is exact (v1).
    pupil_walk : {"auto", "on", "off"}
        The pupil's walk with field angle w (offset d + w·(1 − cos θ), prior
        N(0, ``rig.pupil_walk_sd_mm``²)): considered where the offset is sampled and two
        or more known pans are given; "auto" keeps it where the Laplace evidence of the
        edges favours it (ln B > :data:`WALK_MIN_LOG_BAYES`), "on" always, "off" never.
        The block gains ``pupil_walk_mm`` (estimate or None) and ``pupil_walk_selected``
        (the decision and the evidence's figures).

    Returns
    -------
    MappingPosterior

    Notes
    -----
    Likelihood: each indexed edge is, with probability 1 − ε (ε = 0.02), Gaussian about
    the model with σ = λ·sigma_px, and otherwise stray, uniform over ±0.3 of the local
    square width. Priors: α ~ U(−1, 1.2) restricted to the monotonic branch over the used
    edges (α·max|θ| < π/2); each phase ~ U(±Δ about its least-squares value) (labels fix
    it to that window, the polarity to the parity of k); log λ ~ N(0, 2²); f_px flat
    (f > 0); every s_c ~ N(0, centre_prior_px²) (flat if None). f and s_c are integrated
    out analytically given the rest (a Laplace step that is exact when no edge is an
    outlier) and drawn afterwards from their Gaussian conditional. Sampler: emcee, an
    independence Metropolis move (multivariate t, ν = 8, fitted to the ensemble during an
    adaptive burn-in, then fixed) mixed with DEMove; convergence requires a
    production chain ≥ 50 integrated autocorrelation times (``get_autocorr_time(tol=0)``).
    """
    t0 = time.perf_counter()
    edge_sets = list(edge_sets)
    if not edge_sets:
        raise StageError("mapping: no edge sets given (no [[mapping]] images?)")
    _validate(pixel_pitch_mm, table_radius_mm, square_deg, pupil_offset_mm, rotations_deg,
              len(edge_sets))
    rotations = list(rotations_deg) if rotations_deg is not None else [None] * len(edge_sets)
    geo = Geometry(math.radians(square_deg), float(table_radius_mm), float(pupil_offset_mm))
    rig_p = rig if rig is not None else RigPriors()
    opt = _Options(seed, angles_deg, n_steps, n_burn, max_steps, n_walkers, centre_prior_px,
                   field_reach_deg, picture_extent_px, systematic, pixel_pitch_mm,
                   table_radius_mm, pupil_offset_mm)
    notes: list[str] = []
    # 1. labels: every edge to its square, images of known pan on one numbering
    lab, nuis = _label(edge_sets, rotations, geo, rig_p, opt, notes)
    # 2. the least-squares start (and the pupil's walk), 3. the posterior, 4. the sampler
    nuis, start, walk_record = _start(lab, nuis, geo, rig_p, opt, mode=pupil_walk)
    chain = _sample(lab, start, nuis, geo, opt)
    # 5. draws, edges table, quality gate, results block
    dr, scale_draws = _draws(chain.problem, chain.flat, nuis, rig_p, seed=seed,
                             systematic=systematic, pixel_pitch_mm=pixel_pitch_mm,
                             phase_names=lab.lay.names, table_radius_mm=table_radius_mm)
    _check_converged(chain, notes, require=require_converged)
    summary = _summarise(lab, chain, dr, scale_draws, start, rig_p, geo, opt,
                         walk_record=walk_record, notes=notes)
    post = _posterior(summary, dr, chain, geo, opt, square_deg=square_deg, rotations=rotations,
                      per=lab.per, notes=notes, t0=t0)
    # 6. lateral colour
    if red_sets is not None and blue_sets is not None:
        post = add_lateral_color(post, list(red_sets), list(blue_sets), angles_deg=angles_deg,
                                 seed=seed, n_steps=n_steps, n_burn=n_burn, max_steps=max_steps)
    return post


# --------------------------------------------------------------------------- the steps
@dataclass(frozen=True)
class _Options:
    """The knobs of :func:`fit_mapping` that its steps share (see its parameters)."""

    seed: int
    angles_deg: Sequence[float]
    n_steps: int
    n_burn: int
    max_steps: int
    n_walkers: int | None
    centre_prior_px: float | None
    field_reach_deg: float | None
    picture_extent_px: Sequence[tuple[float, float] | None] | None
    systematic: tuple[float, ...]
    pixel_pitch_mm: float
    table_radius_mm: float
    pupil_offset_mm: float

    @property
    def walk_systematic_mm(self) -> float:
        """The pupil walk's Type-B term (mm; :data:`IMAGE_SYSTEMATIC`), 0 where not given."""
        return float(self.systematic[3]) if len(self.systematic) > 3 else 0.0


@dataclass(frozen=True)
class _Labelled:
    """Every image's edges labelled with their squares and stacked as one problem."""

    per: list[dict[str, Any]]   # per image: edges, labels, pan (indexing.index_images)
    lay: Any                    # the phases' layout (indexing.phase_layout)
    data: tuple                 # (y, sigma, k, image) of the indexed edges (:func:`_stack`)
    n_panned: int               # distinct known pans


@dataclass(frozen=True)
class _Chain:
    """The log-posterior and emcee's flat chain (:func:`measure.mapping.sampler.run_sampler`)."""

    problem: EdgeLikelihood
    flat: np.ndarray
    tau: float
    total: int
    converged: bool
    acceptance: float


@dataclass(frozen=True)
class _Summary:
    """Step 5's products at the posterior median: cameras, edges table, results block."""

    cameras: list
    edges: Any                  # table.Columns: edges.csv
    block: dict[str, Any]
    med: dict[str, Any]
    reach: tuple


def _label(edge_sets, rotations, geo: Geometry, rig_p: RigPriors, opt: _Options,
           notes: list[str]) -> tuple[_Labelled, Any]:
    """Step 1: every edge to its square, images of known pan on one numbering, stacked.

    Also the rig's nuisances; where they sample the pupil offset and the pictures' extents
    are given, the edges next to a picture's ends get their sigma floor. Returns (the
    labelled edges, the nuisances).
    """
    per = index_images(edge_sets, rotations, pixel_pitch_mm=opt.pixel_pitch_mm, geo=geo,
                       notes=notes)
    share_known_pans(per, geo, notes)
    lay = phase_layout(per)
    data = _stack(per)
    n_panned = len({p["pan"] for p in per if p["pan"] is not None})
    nuis = nuisances(rig_p, opt.pupil_offset_mm, opt.table_radius_mm, sample_scale=n_panned >= 2)
    if nuis.pupil_prior_mm is not None and opt.picture_extent_px is not None:
        data = _stack(per, extents=[opt.picture_extent_px[p["i"]] for p in per])
    return _Labelled(per, lay, data, n_panned), nuis


def _start(lab: _Labelled, nuis, geo: Geometry, rig_p: RigPriors, opt: _Options, *,
           mode: str):
    """Step 2: the joint least-squares start, with the pupil's walk where it is kept
    (:func:`_choose_walk`). Returns (nuisances, start, the walk's record)."""
    start = least_squares_start(lab.per, lab.data, lab.lay, nuis, geo,
                                centre_prior_px=opt.centre_prior_px)
    return _choose_walk(lab.per, lab.data, lab.lay, nuis, start, geo, rig_p,
                        n_panned=lab.n_panned, mode=mode, centre_prior_px=opt.centre_prior_px,
                        pupil_offset_mm=opt.pupil_offset_mm,
                        systematic_mm=opt.walk_systematic_mm)


def _sample(lab: _Labelled, start, nuis, geo: Geometry, opt: _Options) -> _Chain:
    """Steps 3 and 4: the log-posterior over the walkers, and emcee from the start (its
    first parameter, α, clipped to ±0.9 where the posterior is not finite there)."""
    data, lay = lab.data, lab.lay
    problem = EdgeLikelihood(*data[:2], data[3], data[2], start.kept.astype(float),
                             stray_widths(start, data, lay, nuis, geo), geo, len(lab.per),
                             lay.phase_map, lay.phase_off, lay.centre,
                             centre_prior_px=opt.centre_prior_px, nuisances=nuis)
    x0 = start.x0.copy()
    if not np.isfinite(problem.log_prob(x0[None])[0]):
        x0[0] = float(np.clip(x0[0], -0.9, 0.9))
    flat, tau, total, converged, acc = run_sampler(problem, x0, start.cov, seed=opt.seed,
                                                   n_walkers=opt.n_walkers, n_burn=opt.n_burn,
                                                   n_steps=opt.n_steps, max_steps=opt.max_steps)
    return _Chain(problem, flat, tau, total, converged, acc)


def _check_converged(chain: _Chain, notes: list[str], *, require: bool) -> None:
    """A chain short of ≥ 50 τ: noted, or :class:`NotConverged` raised if ``require``."""
    if not chain.converged:
        notes.append(str(NotConverged(chain.tau, chain.total)))
        if require:
            raise NotConverged(chain.tau, chain.total)


def _summarise(lab: _Labelled, chain: _Chain, dr, scale_draws, start, rig_p: RigPriors,
               geo: Geometry, opt: _Options, *, walk_record, notes: list[str]) -> _Summary:
    """Step 5: the edges table at the median, the quality gate, the field's reach, the
    results block and the rig's estimates in it."""
    cameras, images_block, edges, used, med = edges_table(lab.per, chain.problem, dr,
                                                          start.kept)
    n_used = int(used.sum())
    rms = quality_gate(lab.per, edges, med["f"], geo, n_used)
    reach = field_reach(edges, med["sc"], med["f"], med["a"], opt.picture_extent_px,
                        opt.field_reach_deg, geo.square_rad)
    block = results_block(dr, sq=geo.square_rad, rms=rms, n_used=n_used, reach=reach,
                          angles_deg=opt.angles_deg, converged=chain.converged, tau=chain.tau,
                          total=chain.total, images_block=images_block, notes=notes)
    rig_summary(block, dr, chain.problem, rig_p, used, seed=opt.seed, notes=notes,
                n_panned=lab.n_panned, scale_prior_draws=scale_draws, walk_record=walk_record)
    return _Summary(cameras, edges, block, med, reach)


def _posterior(summary: _Summary, dr, chain: _Chain, geo: Geometry, opt: _Options, *,
               square_deg: float, rotations, per, notes: list[str],
               t0: float) -> MappingPosterior:
    """The stage's result, its ``setup`` the fit's inputs and median nuisances."""
    setup = _setup_record(summary, chain, geo, opt, square_deg=square_deg, rotations=rotations,
                          per=per, t0=t0)
    return MappingPosterior(param_names=dr.names, samples=dr.samples, converged=chain.converged,
                            tau=float(chain.tau), n_steps=int(chain.total),
                            cameras=tuple(summary.cameras), edge_columns=summary.edges,
                            block=summary.block, notes=tuple(notes), setup=setup)


def _setup_record(summary: _Summary, chain: _Chain, geo: Geometry, opt: _Options, *,
                  square_deg: float, rotations, per, t0: float) -> dict[str, Any]:
    """The fit's inputs and median nuisances (``MappingPosterior.setup``)."""
    med, reach = summary.med, summary.reach
    return dict(pixel_pitch_mm=float(opt.pixel_pitch_mm),
                table_radius_mm=float(opt.table_radius_mm), square_deg=float(square_deg),
                pupil_offset_mm=float(med["d"]), pupil_walk_mm=float(med["w"]),
                square_scale=float(med["sq"] / geo.square_rad - 1.0),
                rotations_deg=rotations, images=[p["name"] for p in per],
                phases_rad=[float(v) for v in med["ph"]], s_c_px=[float(v) for v in med["sc"]],
                seed=opt.seed, acceptance=chain.acceptance, centre_prior_px=opt.centre_prior_px,
                reach_cmp_deg=reach[1], reach_tol_deg=reach[2], n_walkers=opt.n_walkers,
                fit_seconds=time.perf_counter() - t0)
