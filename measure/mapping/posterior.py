"""The mapping posterior: f and α (and the nuisances) from sub-pixel checker-tape edges.

Forward model (docs/conventions.md). Edge ``k`` sits at table azimuth φ₀ + Δ·k (Δ the
square, 2° in the paper's protocol). In image *i*, panned by p_i, its relative azimuth is
φ = φ₀ + Δ·k − p_i (camera-left positive); seen from the entrance pupil d ahead of the
table centre (table radius R) its signed field angle is

    θ = atan2(R·sin φ, R·cos φ − d)

and its position along the tape line (``EdgeSet.s_px``, + toward (cos roll, sin roll)) is

    s = s_c,i − r_px(θ),      r_px(θ) = f_px·g(θ; α) = (f_mm / pitch)·radius(θ, 1, α),

an odd function of θ (camera-left edges have s < s_c for a roll within ±90°).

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
from dataclasses import dataclass, field
from typing import Any

import emcee
import numpy as np
import pandas as pd
from scipy import optimize

from measure.errors import ManifestError, NotConverged, StageError
from measure.model import CameraModel, max_theta, radius, radius_derivative, theta_from_radius
from measure.results import estimate

__all__ = ["MappingPosterior", "SyntheticEdgeSet", "edge_positions_px", "fit_mapping",
           "index_edges", "lateral_color", "synthetic_edge_sets"]

ALPHA_BOUNDS = (-1.0, 1.2)        # prior support of α (uniform)
LOG_NOISE_PRIOR_SD = 2.0           # log λ ~ N(0, 2²): λ = 1 when sigma_px is honest
OUTLIER_FRACTION = 0.02            # prior probability that an indexed edge is stray
OUTLIER_WIDTH_SQUARES = 0.6        # a stray edge lies anywhere within ±0.3 square of its slot
MATCH_TOLERANCE_SQUARES = 0.3      # an edge is indexed to k within this fraction of a square
CENTRE_PRIOR_PX = 10.0             # s_c ~ N(0, 10²): the origin is near the image centre
MAX_RMS_SQUARES = 0.1   # edge residual rms above this fraction of a square: mis-indexed
MIN_TAU_MULTIPLE = 50.0            # chain length ≥ 50 autocorrelation times
_N_EM = 0                          # EM refinements of the outlier weights per evaluation
_T_DF = 8.0                        # degrees of freedom of the independence proposal
_PROPOSAL_WIDEN = 1.15             # proposal scale over the posterior's
_DE_FRACTION = 0.15                # share of DEMove steps in the move mixture
_MAX_SAMPLES = 2000                # posterior draws kept (thinned)


# ----------------------------------------------------------------------------- results
@dataclass(frozen=True)
class MappingPosterior:
    """The posterior of the radial mapping from checker-tape edges.

    Attributes
    ----------
    param_names : tuple of str
        Column names of ``samples``: ``f_mm``, ``alpha``, ``noise_scale``, the phases
        (``phi0_rad`` and/or ``phase_rad[i]``: relative azimuth of edge k = 0 in image i),
        then ``s_c_px[i]`` (image centre along the tape line of image i).
    samples : ndarray, shape (n, p)
        Posterior draws.
    converged : bool
        True when the production chain is ≥ 50 autocorrelation times long.
    tau : float
        Largest integrated autocorrelation time of the sampled parameters, steps.
    n_steps : int
        Length of the production chain, steps (after burn-in).
    cameras : tuple of CameraModel
        One per image: posterior-median centre, the EdgeSet's roll, f_px, α.
    edges : pandas.DataFrame
        One row per input edge: the contract's ``edges.csv`` columns (k, azimuth_deg,
        theta_deg, r_px, sigma_px, residual_px, used) plus image, channel, s_px.
    block : dict
        The ``mapping`` dict of results.json (CONTRACT.md) plus lateral_color_mm,
        reach_deg, converged, tau, n_steps, images (centre/roll/phase per image).
    notes : tuple of str
        Human-readable remarks (convergence, degenerate inputs, dropped edges).
    setup : dict
        The fit's inputs and options (geometry, pans, labels), for provenance and for
        :func:`lateral_color`.
    """

    param_names: tuple[str, ...]
    samples: np.ndarray
    converged: bool
    tau: float
    n_steps: int
    cameras: tuple[CameraModel, ...]
    edges: pd.DataFrame
    block: dict[str, Any]
    notes: tuple[str, ...] = ()
    setup: dict[str, Any] = field(default_factory=dict, repr=False)

    def column(self, name: str) -> np.ndarray:
        """Samples of one parameter by name, shape (n,)."""
        return self.samples[:, self.param_names.index(name)]


@dataclass(frozen=True)
class SyntheticEdgeSet:
    """Stand-in with exactly the fields of ``measure.edges.EdgeSet`` (for synthetic lists)."""

    image: str
    channel: str
    origin_x_px: float
    origin_y_px: float
    roll_rad: float
    s_px: np.ndarray        # shape (N,)
    sigma_px: np.ndarray    # shape (N,)
    polarity: np.ndarray    # shape (N,)
    contrast: np.ndarray    # shape (N,)


# ----------------------------------------------------------------------------- forward model
def _signed_theta(phi_rad, table_radius_mm: float, pupil_offset_mm: float):
    """Signed field angle (rad) of rim azimuth φ seen from the pupil d ahead of the centre."""
    return np.arctan2(table_radius_mm * np.sin(phi_rad),
                      table_radius_mm * np.cos(phi_rad) - pupil_offset_mm)


def edge_positions_px(k, *, phase_rad: float, f_px: float, alpha: float, s_c_px: float,
                      square_rad: float, table_radius_mm: float,
                      pupil_offset_mm: float = 0.0) -> np.ndarray:
    """Position s (px) along the tape line of edges ``k`` in one image.

    Parameters
    ----------
    k : array_like of int
        Edge labels; edge k is at relative azimuth φ = phase_rad + square_rad·k.
    phase_rad : float
        Relative azimuth of edge 0 in this image (φ₀ − pan), radians.
    f_px, alpha : float
        Paraxial focal length (px) and signed mapping parameter.
    s_c_px : float
        Image centre along the line, px from the EdgeSet's origin.
    square_rad, table_radius_mm, pupil_offset_mm : float
        Square size (rad), table radius (mm), entrance pupil ahead of the centre (mm).

    Returns
    -------
    ndarray, shape of ``k``

    Examples
    --------
    >>> s = edge_positions_px([-1, 0, 1], phase_rad=0.0, f_px=500.0, alpha=0.0, s_c_px=3.0,
    ...                       square_rad=np.radians(2), table_radius_mm=525.0)
    >>> np.round(s, 3).tolist()
    [20.453, 3.0, -14.453]
    """
    phi = phase_rad + square_rad * np.asarray(k, dtype=np.float64)
    theta = _signed_theta(phi, table_radius_mm, pupil_offset_mm)
    return s_c_px - np.asarray(radius(theta, f_px, alpha))


def synthetic_edge_sets(*, f_mm: float, alpha: float, pixel_pitch_mm: float,
                        table_radius_mm: float = 525.0, square_deg: float = 2.0,
                        pupil_offset_mm: float = 0.0, phi0_deg: float = 0.37,
                        pans_deg: Sequence[float] = (0.0,),
                        centre_s_px: Sequence[float] | None = None,
                        roll_deg: Sequence[float] | None = None, noise_px: float = 0.02,
                        max_theta_deg: float = 100.0, s_range_px: tuple[float, float] | None = None,
                        channel: str = "green", seed: int = 0) -> list[SyntheticEdgeSet]:
    """Edge lists drawn from this module's forward model (tests and benchmarks).

    Every edge with |θ| ≤ ``max_theta_deg`` on the monotonic branch (and inside
    ``s_range_px`` from the origin, if given) is kept; positions get Gaussian noise whose
    per-edge σ is ``noise_px`` × U(0.7, 1.3) (and ``sigma_px`` states it exactly). The
    renderer (``measure.synth``) is the independent check; this one is exact by design.

    Returns
    -------
    list of SyntheticEdgeSet, one per pan, each sorted by s.
    """
    rng = np.random.default_rng(seed)
    n = len(pans_deg)
    centre_s_px = [rng.uniform(-6, 6) for _ in range(n)] if centre_s_px is None else centre_s_px
    roll_deg = [0.0] * n if roll_deg is None else roll_deg
    sq = math.radians(square_deg)
    f_px = f_mm / pixel_pitch_mm
    out = []
    for i, pan in enumerate(pans_deg):
        phase = math.radians(phi0_deg - pan)
        kmax = math.ceil((math.radians(max_theta_deg) + abs(phase)) / sq) + 3
        k = np.arange(-kmax, kmax + 1)
        theta = _signed_theta(phase + sq * k, table_radius_mm, pupil_offset_mm)
        ok = np.abs(theta) <= math.radians(max_theta_deg) + 1e-12
        if alpha > 0:
            ok &= alpha * np.abs(theta) < 0.98 * math.pi / 2
        k = k[ok]
        s_true = edge_positions_px(k, phase_rad=phase, f_px=f_px, alpha=alpha,
                                   s_c_px=centre_s_px[i], square_rad=sq,
                                   table_radius_mm=table_radius_mm,
                                   pupil_offset_mm=pupil_offset_mm)
        if s_range_px is not None:
            keep = (s_true >= s_range_px[0]) & (s_true <= s_range_px[1])
            k, s_true = k[keep], s_true[keep]
        sigma = noise_px * rng.uniform(0.7, 1.3, k.size)
        s = s_true + rng.normal(0.0, 1.0, k.size) * sigma
        pol = np.where(k % 2 == 0, 1, -1).astype(np.int8)
        order = np.argsort(s)
        roll = math.radians(roll_deg[i])
        out.append(SyntheticEdgeSet(image=f"mapping/m{i:02d}.tif", channel=channel,
                                    origin_x_px=1000.0, origin_y_px=656.0, roll_rad=roll,
                                    s_px=s[order], sigma_px=sigma[order], polarity=pol[order],
                                    contrast=np.ones(k.size)))
    return out


# ----------------------------------------------------------------------------- indexing
@dataclass(frozen=True)
class _Geometry:
    square_rad: float
    table_radius_mm: float
    pupil_offset_mm: float

    @property
    def gain(self) -> float:
        """dθ/dφ on the axis: R/(R − d)."""
        return self.table_radius_mm / (self.table_radius_mm - self.pupil_offset_mm)


def _predict(k, x, geo: _Geometry):
    f_px, alpha, s_c, phase = x
    return edge_positions_px(k, phase_rad=phase, f_px=f_px, alpha=alpha, s_c_px=s_c,
                             square_rad=geo.square_rad, table_radius_mm=geo.table_radius_mm,
                             pupil_offset_mm=geo.pupil_offset_mm)


def _central_spacing(s: np.ndarray, pol: np.ndarray) -> float:
    """Typical distance (px) between consecutive edges near s = 0 (robust to gaps/strays)."""
    near = np.sort(np.argsort(np.abs(s))[: min(s.size, 15)])
    ss, pp = s[near], pol[near]
    d = np.diff(ss)
    alt = (pp[1:] * pp[:-1] < 0) | (pp[1:] == 0) | (pp[:-1] == 0)
    cand = d[alt & (d > 0)] if np.any(alt & (d > 0)) else d[d > 0]
    if cand.size == 0:
        return float("nan")
    u = float(np.median(cand))
    for _ in range(3):                       # re-centre on diffs of about one square
        sel = cand[(cand > 0.6 * u) & (cand < 1.45 * u)]
        if sel.size == 0:
            break
        u = float(np.median(sel))
    return u


def _grow(s: np.ndarray, pol: np.ndarray, u: float, seed: int, max_gap: int = 12):
    """Walk outward from edge ``seed`` assigning consecutive indices m (m increases with s).

    The next position is extrapolated from the last accepted edges (quadratic in m when
    there are enough); an edge is taken when it is within 0.3 of the local spacing and its
    polarity alternates. Gaps (missing squares, occluded stretches) are stepped over.
    """
    m = np.full(s.size, np.iinfo(np.int64).min, dtype=np.int64)
    m[seed] = 0
    pol0 = pol[seed]
    taken = np.zeros(s.size, bool)
    taken[seed] = True
    for direction in (+1, -1):
        ms, ss = [0], [s[seed]]
        cur = 0
        while True:
            found = False
            for step in range(1, max_gap + 1):
                mt = cur + direction * step
                if len(ms) >= 4:
                    deg = 2 if len(ms) >= 5 else 1
                    cm, cs = np.array(ms[-6:], float), np.array(ss[-6:], float)
                    c = np.polyfit(cm, cs, deg)
                    pred = np.polyval(c, mt)
                    loc = abs(np.polyval(np.polyder(c), mt))
                elif len(ms) >= 2:
                    loc = abs(ss[-1] - ss[-2]) / max(abs(ms[-1] - ms[-2]), 1)
                    pred = ss[-1] + direction * loc * abs(mt - ms[-1])
                else:
                    loc = u
                    pred = ss[-1] + direction * u * step
                if not np.isfinite(pred) or loc <= 0.05 * u:
                    break
                dist = np.abs(s - pred)
                dist[taken] = np.inf
                j = int(np.argmin(dist))
                if dist[j] < MATCH_TOLERANCE_SQUARES * loc:
                    want = pol0 * (1 if (mt % 2 == 0) else -1)
                    if pol[j] == 0 or pol0 == 0 or pol[j] == want:
                        m[j] = mt
                        taken[j] = True
                        ms.append(mt)
                        ss.append(s[j])
                        cur = mt
                        found = True
                        break
                if direction * (pred - (s.max() if direction > 0 else s.min())) > loc:
                    break                     # predicted beyond the last edge
            if not found:
                break
    ok = m != np.iinfo(np.int64).min
    return m, ok


def _assign(s, pol, x, geo: _Geometry, kmin: int, kmax: int):
    """Label every edge with the nearest predicted k (within tolerance, parity-consistent)."""
    k_all = np.arange(kmin, kmax + 1)
    pred = _predict(k_all, x, geo)
    good = np.isfinite(pred)
    if x[1] > 0:
        th = np.abs(_signed_theta(x[3] + geo.square_rad * k_all, geo.table_radius_mm,
                                  geo.pupil_offset_mm))
        good &= x[1] * th < math.pi / 2
    k_all, pred = k_all[good], pred[good]
    k = np.full(s.size, -10**9, dtype=np.int64)
    if k_all.size < 2:
        return k, np.zeros(s.size, bool)
    order = np.argsort(pred)
    kp, sp = k_all[order], pred[order]
    spacing = np.gradient(sp)
    idx = np.clip(np.searchsorted(sp, s), 1, sp.size - 1)
    left = np.abs(s - sp[idx - 1]) <= np.abs(s - sp[idx])
    near = np.where(left, idx - 1, idx)
    dist = np.abs(s - sp[near])
    want = np.where(kp[near] % 2 == 0, 1, -1)
    ok = (dist < MATCH_TOLERANCE_SQUARES * spacing[near]) & ((pol == 0) | (pol == want))
    # two edges in one slot: keep the closer one
    kk = kp[near]
    for val in np.unique(kk[ok]):
        js = np.flatnonzero(ok & (kk == val))
        if js.size > 1:
            keep = js[np.argmin(dist[js])]
            ok[js[js != keep]] = False
    k[ok] = kk[ok]
    return k, ok


def _ls_one(s, sig, k, x0, geo: _Geometry, fixed_phase: float | None = None):
    """Robust least squares of (f_px, α, s_c, phase) for one image; returns x, z-scores."""
    def unpack(p):
        return (p[0], p[1], p[2], fixed_phase if fixed_phase is not None else p[3])

    def res(p):
        return (s - _predict(k, unpack(p), geo)) / sig

    p0 = list(x0) if fixed_phase is None else list(x0[:3])
    lo = [1e-9, ALPHA_BOUNDS[0], -np.inf] + ([-np.inf] if fixed_phase is None else [])
    hi = [np.inf, ALPHA_BOUNDS[1], np.inf] + ([np.inf] if fixed_phase is None else [])
    p0[1] = float(np.clip(p0[1], lo[1] + 1e-6, hi[1] - 1e-6))
    sc = float(np.median(np.abs(res(np.array(p0)))))
    sol = optimize.least_squares(res, p0, bounds=(lo, hi), loss="soft_l1",
                                 f_scale=max(3.0, 3 * sc), x_scale="jac", max_nfev=200)
    return np.array(unpack(sol.x), float), res(sol.x)


def index_edges(s_px, polarity, sigma_px, *, pixel_pitch_mm: float, table_radius_mm: float,
                square_deg: float, pupil_offset_mm: float = 0.0, image: str = "image"):
    """Label the edges of one image with integer k (edge k at relative azimuth phase + Δ·k).

    Seeds from the spacing near s = 0, grows outward by local extrapolation (gaps and
    strays skipped), then alternates a robust least-squares fit of the physical model with
    reassignment of every edge to its nearest predicted position.

    Parameters
    ----------
    s_px, polarity, sigma_px : array_like, shape (N,)
        The EdgeSet's fields.
    pixel_pitch_mm, table_radius_mm, square_deg, pupil_offset_mm : float
        Geometry (only used to give f in mm in the start; labels do not depend on it).
    image : str
        Name for error messages.

    Returns
    -------
    k : ndarray of int64, shape (N,)
        Labels (meaningful where ``ok``); k even ↔ polarity +1 (dark→bright with s).
    ok : ndarray of bool, shape (N,)
    x : ndarray, shape (4,)
        Least-squares start (f_px, α, s_c_px, phase_rad).

    Raises
    ------
    StageError
        Fewer than 3 edges could be indexed.
    """
    s = np.asarray(s_px, float)
    pol = np.sign(np.asarray(polarity, float)).astype(int)
    sig = np.asarray(sigma_px, float)
    geo = _Geometry(math.radians(square_deg), table_radius_mm, pupil_offset_mm)
    if s.size < 3:
        raise StageError(f"{image}: only {s.size} tape edges found; at least 3 are needed "
                         "for the mapping")
    u = _central_spacing(s, pol)
    if not np.isfinite(u) or u <= 0:
        raise StageError(f"{image}: cannot find the spacing of the tape edges")
    seed = int(np.argmin(np.abs(s)))
    m, ok = _grow(s, pol, u, seed)
    if ok.sum() < 3:
        raise StageError(f"{image}: fewer than 3 tape edges could be indexed")
    # k increases with azimuth, i.e. toward smaller s; parity of k follows the polarity
    k_off = 0 if (pol[seed] >= 0) else 1
    k = k_off - m
    f_px = u / (geo.square_rad * geo.gain)
    x = np.array([f_px, 0.0, s[seed] + f_px * geo.gain * geo.square_rad * k_off, 0.0])
    # linear start of s_c (phase 0): s ≈ s_c − f·gain·Δ·k near the axis
    kk, ss = k[ok], s[ok]
    x[2] = float(np.median(ss + f_px * geo.gain * geo.square_rad * kk))
    for _ in range(4):
        ksel, ssel, sgsel = k[ok], s[ok], sig[ok]
        fixed = 0.0 if ok.sum() < 5 else None
        x, _z = _ls_one(ssel, np.maximum(sgsel, 1e-6), ksel, x, geo, fixed_phase=fixed)
        # keep the phase within ±Δ/2 by relabelling (k → k − 2n keeps parity)
        n2 = int(np.round(x[3] / (2 * geo.square_rad)))
        if n2:
            x[3] -= 2 * n2 * geo.square_rad
        span = int(np.ceil(math.pi / geo.square_rad)) + 2
        k_new, ok_new = _assign(s, pol, x, geo, -span, span)
        if ok_new.sum() < 3:
            break
        if np.array_equal(ok_new, ok) and np.array_equal(k_new[ok_new], k[ok]):
            break
        k, ok = k_new, ok_new
    if ok.sum() < 3:
        raise StageError(f"{image}: fewer than 3 tape edges could be indexed")
    return k, ok, x


# ----------------------------------------------------------------------------- the posterior
class _Problem:
    """Data, parameter layout and the vectorised log-posterior of (α, phases, log λ)."""

    def __init__(self, y, sigma, img, k, p0, out_width, geo: _Geometry, n_img: int,
                 phase_map: np.ndarray, phase_off: np.ndarray, phase_centre: np.ndarray,
                 fixed_phases: np.ndarray | None = None, centre_prior_px: float | None = None):
        self.wp = 0.0 if not centre_prior_px else 1.0 / centre_prior_px**2
        self.y, self.sigma, self.img, self.k = y, sigma, img, k.astype(float)
        self.p0 = p0
        self.log_out = np.log(OUTLIER_FRACTION / out_width)   # shape (N,)
        self.geo = geo
        self.n_img = n_img
        self.onehot = np.zeros((y.size, n_img))
        self.onehot[np.arange(y.size), img] = 1.0
        self.phase_map = phase_map        # (n_img, n_phase)
        self.phase_off = phase_off        # (n_img,)
        self.phase_centre = phase_centre  # (n_phase,) prior window centre
        self.fixed = fixed_phases         # (n_img,) or None: phases not sampled
        self.n_phase = 0 if fixed_phases is not None else phase_map.shape[1]
        self.ndim = 2 + self.n_phase
        self.used = p0 > 0.5

    def phases(self, x):
        if self.fixed is not None:
            return np.broadcast_to(self.fixed, (x.shape[0], self.n_img))
        return x[:, 1:1 + self.n_phase] @ self.phase_map.T + self.phase_off

    def linear(self, x):
        """Conditional solution of (f_px, s_c) for each row of x, shape (W, P)."""
        alpha = x[:, :1]
        lam2 = np.exp(2 * x[:, -1:])
        phi = self.phases(x)[:, self.img] + self.geo.square_rad * self.k
        theta = _signed_theta(phi, self.geo.table_radius_mm, self.geo.pupil_offset_mm)
        h = -np.asarray(radius(theta, 1.0, alpha))               # (W, N)
        tau2 = lam2 * self.sigma**2
        w = self.p0 / tau2
        for it in range(_N_EM + 1):
            # the centre prior N(0, 1/wp) acts as one pseudo-edge per image at y = 0, h = 0
            wi = np.maximum(w @ self.onehot + self.wp, 1e-300)    # (W, n_img)
            hbar = ((w * h) @ self.onehot) / wi
            ybar = ((w * self.y) @ self.onehot) / wi
            dh = h - hbar[:, self.img]
            dy = self.y - ybar[:, self.img]
            shh = np.maximum(np.sum(w * dh * dh, axis=1)
                             + self.wp * np.sum(hbar * hbar, axis=1), 1e-300)
            f = (np.sum(w * dh * dy, axis=1) + self.wp * np.sum(hbar * ybar, axis=1)) / shh
            r = dy - f[:, None] * dh
            if it < _N_EM:
                lin = np.log1p(-OUTLIER_FRACTION) - 0.5 * r * r / tau2 - 0.5 * np.log(
                    2 * np.pi * tau2)
                p = np.exp(lin - np.logaddexp(lin, self.log_out))
                w = p / tau2
        sc = ybar - f[:, None] * hbar
        return dict(f=f, shh=shh, wi=wi, hbar=hbar, ybar=ybar, r=r, tau2=tau2,
                    theta=theta, w=w, sc=sc)

    def log_prob(self, x):
        x = np.atleast_2d(x)
        out = np.full(x.shape[0], -np.inf)
        alpha = x[:, 0]
        ok = (alpha > ALPHA_BOUNDS[0]) & (alpha < ALPHA_BOUNDS[1]) & np.all(np.isfinite(x), 1)
        ok &= np.abs(x[:, -1]) < 12
        if self.n_phase:
            ok &= np.all(np.abs(x[:, 1:1 + self.n_phase] - self.phase_centre)
                         < self.geo.square_rad, axis=1)
        if not np.any(ok):
            return out
        xs = x[ok]
        sol = self.linear(xs)
        r, tau2 = sol["r"], sol["tau2"]
        lin = np.log1p(-OUTLIER_FRACTION) - 0.5 * r * r / tau2 - 0.5 * np.log(2 * np.pi * tau2)
        ll = np.sum(np.logaddexp(lin, self.log_out), axis=1)
        n_lin = 1 + self.n_img
        if self.wp > 0:
            ll += -0.5 * self.wp * np.sum(sol["sc"] ** 2, axis=1) + 0.5 * self.n_img * np.log(
                self.wp / (2 * np.pi))
        ll += 0.5 * n_lin * np.log(2 * np.pi) - 0.5 * (np.log(sol["shh"])
                                                       + np.sum(np.log(sol["wi"]), axis=1))
        thmax = np.max(np.abs(sol["theta"]) * self.used, axis=1)
        good = (sol["f"] > 0) & ~((xs[:, 0] > 0) & (xs[:, 0] * thmax >= math.pi / 2))
        lp = -0.5 * (xs[:, -1] / LOG_NOISE_PRIOR_SD) ** 2
        val = np.where(good, ll + lp, -np.inf)
        out[ok] = np.where(np.isfinite(val), val, -np.inf)
        return out

    def draw_linear(self, x, rng):
        """Draw (f_px, s_c (n_img)) from their Gaussian conditional for each row of x."""
        sol = self.linear(x)
        f = sol["f"] + rng.standard_normal(x.shape[0]) / np.sqrt(sol["shh"])
        sc = (sol["ybar"] - f[:, None] * sol["hbar"]
              + rng.standard_normal(sol["wi"].shape) / np.sqrt(sol["wi"]))
        return f, sc

    def responsibilities(self, x):
        sol = self.linear(np.atleast_2d(x))
        r, tau2 = sol["r"][0], sol["tau2"][0]
        lin = np.log1p(-OUTLIER_FRACTION) - 0.5 * r * r / tau2 - 0.5 * np.log(2 * np.pi * tau2)
        return np.exp(lin - np.logaddexp(lin, self.log_out)), sol


class _IndependenceMove(emcee.moves.MHMove):
    """Metropolis–Hastings with a fixed multivariate-t proposal (an independence sampler).

    The proposal is the Laplace approximation of the posterior (re-estimated from the
    burn-in ensemble), widened and heavy-tailed, so the acceptance is high and the chain
    mixes in a few steps. It is mixed with emcee's DEMove for robustness.
    """

    def __init__(self, mean, cov, df: float = _T_DF):
        self.df = df
        self.set(mean, cov)
        super().__init__(self._propose)

    def set(self, mean, cov):
        self.mean = np.asarray(mean, float)
        self.chol = np.linalg.cholesky(cov)
        self.icov_chol = np.linalg.inv(self.chol)

    def logq(self, x):
        z = (x - self.mean) @ self.icov_chol.T
        return -0.5 * (self.df + z.shape[1]) * np.log1p(np.sum(z * z, axis=1) / self.df)

    def _propose(self, coords, random):
        n, p = coords.shape
        z = random.standard_normal((n, p))
        u = random.chisquare(self.df, n)
        new = self.mean + (z @ self.chol.T) * np.sqrt(self.df / u)[:, None]
        return new, self.logq(coords) - self.logq(new)


def _safe_cov(cov, scales):
    """A positive-definite covariance: ``cov`` if usable, else diag(scales²)."""
    p = len(scales)
    c = np.asarray(cov, float) if cov is not None else None
    if c is None or c.shape != (p, p) or not np.all(np.isfinite(c)):
        return np.diag(np.square(scales))
    c = 0.5 * (c + c.T)
    sd = np.sqrt(np.clip(np.diag(c), 0, None))
    sd_cap = np.minimum(np.where(sd > 0, sd, scales), scales * 50)
    sd_cap = np.maximum(sd_cap, scales * 1e-6)
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = c / np.outer(np.where(sd > 0, sd, 1), np.where(sd > 0, sd, 1))
    corr = np.where(np.isfinite(corr), corr, 0)
    np.fill_diagonal(corr, 1.0)
    c = corr * np.outer(sd_cap, sd_cap)
    for jitter in (0, 1e-10, 1e-6, 1e-3, 1e-1):
        try:
            np.linalg.cholesky(c + jitter * np.diag(np.diag(c)))
            return c + jitter * np.diag(np.diag(c))
        except np.linalg.LinAlgError:
            continue
    return np.diag(np.square(sd_cap))


def _sample(problem: _Problem, x0, cov0, *, seed: int, n_walkers: int | None,
            n_burn: int, n_steps: int, max_steps: int):
    """Run emcee; returns flat samples (n, P), tau, production length, converged, acc."""
    ndim = problem.ndim
    nw = n_walkers or max(24, 4 * ndim)
    nw += nw % 2
    rs = np.random.RandomState(seed)
    scales = np.sqrt(np.clip(np.diag(cov0), 1e-30, None))
    cov = _safe_cov(cov0, scales) * _PROPOSAL_WIDEN**2
    move = _IndependenceMove(x0, cov)
    # initial ensemble from the proposal, inside the prior
    p0 = np.empty((0, ndim))
    for _ in range(50):
        cand, _f = move._propose(np.tile(x0, (4 * nw, 1)), rs)
        lp = problem.log_prob(cand)
        p0 = np.vstack([p0, cand[np.isfinite(lp)]])
        if len(p0) >= nw:
            break
    if len(p0) < nw:
        lp0 = problem.log_prob(x0[None])
        if not np.isfinite(lp0[0]):
            raise StageError("mapping fit: the least-squares start has zero posterior density")
        extra = x0 + rs.standard_normal((nw - len(p0), ndim)) * scales * 1e-3
        p0 = np.vstack([p0, extra])
    p0 = p0[:nw]
    moves = [(move, 1 - _DE_FRACTION), (emcee.moves.DEMove(), _DE_FRACTION)]
    sampler = emcee.EnsembleSampler(nw, ndim, problem.log_prob, vectorize=True, moves=moves)
    sampler.random_state = rs.get_state()
    # adaptive burn-in: re-fit the proposal to the ensemble until it is accepted often
    state = p0
    chunk_b = max(10, n_burn // 3)
    for _round in range(8):
        sampler.reset()
        state = sampler.run_mcmc(state, chunk_b, skip_initial_state_check=True)
        flat = sampler.get_chain(discard=chunk_b // 2).reshape(-1, ndim)
        c = np.cov(flat, rowvar=False).reshape(ndim, ndim)
        sc = np.sqrt(np.clip(np.diag(c), 1e-30, None)) if np.all(np.isfinite(c)) else scales
        move.set(np.median(flat, axis=0), _safe_cov(c, sc) * _PROPOSAL_WIDEN**2)
        if _round >= 2 and float(np.mean(sampler.acceptance_fraction)) > 0.3:
            break
    sampler.reset()
    total = 0
    tau = np.inf
    chunk = n_steps
    while True:
        state = sampler.run_mcmc(state, chunk, skip_initial_state_check=True)
        total += chunk
        taus = sampler.get_autocorr_time(tol=0)
        tau = float(np.max(taus)) if np.all(np.isfinite(taus)) else float("inf")
        if total >= MIN_TAU_MULTIPLE * tau or total >= max_steps:
            break
        need = math.ceil(MIN_TAU_MULTIPLE * tau * 1.1) - total
        chunk = int(min(max(need, n_steps // 2), max_steps - total))
    converged = bool(np.isfinite(tau) and total >= MIN_TAU_MULTIPLE * tau)
    thin = max(1, int(tau / 2)) if np.isfinite(tau) else 1
    flat = sampler.get_chain(thin=thin).reshape(-1, ndim)
    if flat.shape[0] > _MAX_SAMPLES:
        flat = flat[rs.choice(flat.shape[0], _MAX_SAMPLES, replace=False)]
    acc = float(np.mean(sampler.acceptance_fraction))
    return flat, tau, total, converged, acc


#: Type-B standard uncertainties of a mapping measured on pictures: (relative in f, in α).
#: The rms errors of the pipeline on the rendered sessions of benchmarks/sweep_sessions.py
#: (43 cases, lenses α −0.3…0.7, stops 90–110°, JPEG/TIFF/DNG/film scan, rolls, offsets,
#: cuts): f 0.0049 %, α 2.3e-4 (α ≈ 0 excluded, where α is known to ±0.003 anyway), where
#: the posterior alone covered the truth in 95 % intervals for 82 % (f) and 84 % (α) of
#: them; edge positions on real pixels carry PSF-, JPEG- and footprint-dependent biases of
#: a few thousandths of a pixel that the per-edge noise does not describe.
IMAGE_SYSTEMATIC = (4.9e-5, 2.3e-4)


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


def _edge_arrays(es, idx):
    name = str(getattr(es, "image", f"image {idx}"))
    try:
        s = np.asarray(es.s_px, float).ravel()
        sg = np.asarray(es.sigma_px, float).ravel()
        pol = np.asarray(es.polarity, float).ravel()
        roll = float(es.roll_rad)
        ox, oy = float(es.origin_x_px), float(es.origin_y_px)
    except (AttributeError, TypeError, ValueError) as exc:
        raise StageError(f"{name}: not an EdgeSet ({exc})") from None
    if not (s.size == sg.size == pol.size):
        raise StageError(f"{name}: s_px, sigma_px and polarity differ in length")
    if not all(np.isfinite(v) for v in (roll, ox, oy)):
        raise StageError(f"{name}: origin or roll is not finite")
    return name, s, sg, pol, roll, ox, oy


def _q(x, p):
    return float(np.quantile(x, p))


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
                systematic: tuple[float, float] = (0.0, 0.0)) -> MappingPosterior:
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
    systematic : (float, float)
        Type-B standard uncertainties (relative in f, absolute in α) convolved into the
        posterior draws: what the edges of real pictures carry beyond their noise (see
        :data:`IMAGE_SYSTEMATIC`). The pipeline passes that; edge lists drawn from the model
        itself have none (the default).
    require_converged : bool
        Raise :class:`NotConverged` instead of returning ``converged=False``.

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
    geo = _Geometry(math.radians(square_deg), float(table_radius_mm), float(pupil_offset_mm))
    notes: list[str] = []

    # --- index every image
    per = []
    for i, es in enumerate(edge_sets):
        name, s, sg, pol, roll, ox, oy = _edge_arrays(es, i)
        finite = np.isfinite(s) & np.isfinite(sg) & (sg > 0)
        if (~finite).any():
            notes.append(f"{name}: {int((~finite).sum())} edges with non-finite position or "
                         "sigma ignored")
        try:
            k, ok, x = index_edges(s[finite], pol[finite], sg[finite],
                                   pixel_pitch_mm=pixel_pitch_mm,
                                   table_radius_mm=table_radius_mm, square_deg=square_deg,
                                   pupil_offset_mm=pupil_offset_mm, image=name)
        except StageError as exc:
            if len(edge_sets) == 1:
                raise
            notes.append(f"{exc}; image left out")
            continue
        kf = np.full(s.size, -10**9, np.int64)
        okf = np.zeros(s.size, bool)
        kf[finite], okf[finite] = k, ok
        per.append(dict(i=i, name=name, s=s, sg=sg, pol=pol, roll=roll, ox=ox, oy=oy, k=kf,
                        ok=okf, x=x, pan=rotations[i],
                        channel=str(getattr(es, "channel", "green"))))
    if not per:
        raise StageError("mapping: no image gave indexable tape edges")

    # --- phases: known pans share φ0 (labels shifted to one global numbering)
    known = [p for p in per if p["pan"] is not None]
    if known:
        ref = known[0]
        phi0_ref = ref["x"][3] + math.radians(ref["pan"])
        for p in known[1:]:
            phi0_i = p["x"][3] + math.radians(p["pan"])
            shift = (phi0_i - phi0_ref) / geo.square_rad
            n = int(np.round(shift))
            if abs(shift - n) > 0.25 or n % 2:
                notes.append(f"{p['name']}: rotation_deg {p['pan']} disagrees with the tape "
                             "phase of the first image; its pan is treated as unknown")
                p["pan"] = None
                continue
            p["k"] = np.where(p["ok"], p["k"] + n, p["k"])
            p["x"][3] -= n * geo.square_rad
    known = [p for p in per if p["pan"] is not None]
    n_img = len(per)
    cols = []
    phase_map = np.zeros((n_img, 0))
    phase_off = np.zeros(n_img)
    centre = []
    names_phase = []
    if known:
        col = np.array([1.0 if p["pan"] is not None else 0.0 for p in per])
        phase_map = np.column_stack([col])
        phase_off = np.array([-math.radians(p["pan"]) if p["pan"] is not None else 0.0
                              for p in per])
        centre.append(known[0]["x"][3] + math.radians(known[0]["pan"]))
        names_phase.append("phi0_rad")
    for j, p in enumerate(per):
        if p["pan"] is None:
            col = np.zeros(n_img)
            col[j] = 1.0
            cols.append(col)
            centre.append(p["x"][3])
            names_phase.append(f"phase_rad[{j}]")
    if cols:
        phase_map = np.column_stack([phase_map, *cols]) if phase_map.size else np.column_stack(cols)
    centre = np.array(centre)

    # --- joint robust least squares start over (f, α, phases, s_c)
    y = np.concatenate([p["s"][p["ok"]] for p in per])
    sig = np.concatenate([p["sg"][p["ok"]] for p in per])
    kk = np.concatenate([p["k"][p["ok"]] for p in per])
    img = np.concatenate([np.full(int(p["ok"].sum()), j) for j, p in enumerate(per)])
    n_phase = phase_map.shape[1]

    def pred_all(v):
        f_px, alpha = v[0], v[1]
        ph = phase_map @ v[2:2 + n_phase] + phase_off
        sc = v[2 + n_phase:]
        phi = ph[img] + geo.square_rad * kk
        th = _signed_theta(phi, geo.table_radius_mm, geo.pupil_offset_mm)
        return sc[img] - np.asarray(radius(th, f_px, alpha))

    f_start = float(np.median([p["x"][0] for p in per]))
    a_start = float(np.median([p["x"][1] for p in per]))
    v0 = np.concatenate([[f_start, a_start], centre, [p["x"][2] for p in per]])
    lo = np.concatenate([[1e-9, ALPHA_BOUNDS[0] + 1e-6], centre - geo.square_rad,
                         np.full(n_img, -np.inf)])
    hi = np.concatenate([[np.inf, ALPHA_BOUNDS[1] - 1e-6], centre + geo.square_rad,
                         np.full(n_img, np.inf)])
    v0 = np.clip(v0, lo + 1e-12, hi - 1e-12)
    w_ok = np.ones(y.size, bool)
    lam_start = 1.0
    for _ in range(3):
        def res(v, w_ok=w_ok, lam_start=lam_start):
            r = ((y - pred_all(v)) / sig)[w_ok]
            if centre_prior_px:              # the centre prior, in units of the edge noise
                r = np.concatenate([r, v[2 + n_phase:] / centre_prior_px * lam_start])
            return r
        sol = optimize.least_squares(res, v0, bounds=(lo, hi), x_scale="jac", max_nfev=300)
        v0 = sol.x
        z = (y - pred_all(v0)) / sig
        scale = max(1.4826 * float(np.median(np.abs(z[w_ok]))), 1e-3)
        new_ok = np.abs(z) < 6 * scale
        lam_start = scale
        if new_ok.sum() < 3 or np.array_equal(new_ok, w_ok):
            break
        w_ok = new_ok
    n_used = int(w_ok.sum())
    dof = max(n_used - (2 + n_phase + n_img), 1)
    lam_hat = float(np.sqrt(np.sum(z[w_ok] ** 2) / dof))
    lam_hat = float(np.clip(lam_hat, math.exp(-8), math.exp(8)))
    jac = sol.jac
    try:
        cov_v = np.linalg.pinv(jac.T @ jac) * lam_hat**2
    except np.linalg.LinAlgError:
        cov_v = np.full((v0.size, v0.size), np.nan)
    sel = [1, *range(2, 2 + n_phase)]
    cov_nl = np.full((2 + n_phase, 2 + n_phase), 0.0)
    cov_nl[: 1 + n_phase, : 1 + n_phase] = cov_v[np.ix_(sel, sel)]
    cov_nl[-1, -1] = 1.0 / (2 * max(dof, 1))
    prior_sd = np.array([0.3] + [geo.square_rad / 2] * n_phase + [0.5])
    d = np.sqrt(np.clip(np.diag(cov_nl), 0, None))
    bad = ~np.isfinite(d) | (d <= 0) | (d > prior_sd)
    if bad.any():
        cov_nl = np.diag(np.where(bad, prior_sd, d) ** 2)
    x0 = np.concatenate([[v0[1]], v0[2:2 + n_phase], [math.log(lam_hat)]])

    # local square width (outlier density) from the start model
    f_px0 = v0[0]
    ph0 = (phase_map @ v0[2:2 + n_phase] + phase_off)[img] + geo.square_rad * kk
    th0 = _signed_theta(ph0, geo.table_radius_mm, geo.pupil_offset_mm)
    th1 = _signed_theta(ph0 + geo.square_rad, geo.table_radius_mm, geo.pupil_offset_mm)
    width = np.abs(np.asarray(radius(th1, f_px0, v0[1])) - np.asarray(radius(th0, f_px0, v0[1])))
    width = np.maximum(width * OUTLIER_WIDTH_SQUARES, 1e-3)
    problem = _Problem(y, sig, img, kk, w_ok.astype(float), width, geo, n_img, phase_map,
                       phase_off, centre, centre_prior_px=centre_prior_px)
    if not np.isfinite(problem.log_prob(x0[None])[0]):
        x0[0] = float(np.clip(x0[0], -0.9, 0.9))
    flat, tau, total, converged, acc = _sample(problem, x0, cov_nl, seed=seed,
                                               n_walkers=n_walkers, n_burn=n_burn,
                                               n_steps=n_steps, max_steps=max_steps)
    rng = np.random.default_rng(seed + 1)
    f_px_s, sc_s = problem.draw_linear(flat, rng)
    alpha_s = flat[:, 0]
    u_f, u_a = (float(x) for x in systematic)
    if u_f > 0 or u_a > 0:  # the Type-B terms, independent of the noise (docs/method.md)
        srng = np.random.default_rng(seed + 7)
        f_px_s = f_px_s * (1.0 + u_f * srng.standard_normal(f_px_s.size))
        alpha_s = alpha_s + u_a * srng.standard_normal(alpha_s.size)
    lam_s = np.exp(flat[:, -1])
    f_mm_s = f_px_s * pixel_pitch_mm
    names = ["f_mm", "alpha", "noise_scale", *names_phase] + [f"s_c_px[{j}]" for j in range(n_img)]
    samples = np.column_stack([f_mm_s, alpha_s, lam_s, flat[:, 1:1 + n_phase], sc_s])
    if not converged:
        msg = str(NotConverged(tau, total))
        notes.append(msg)
        if require_converged:
            raise NotConverged(tau, total)

    # --- medians, responsibilities, edges table
    x_med = np.median(flat, axis=0)
    pr, _sol = problem.responsibilities(x_med)
    used = (pr > 0.5) & w_ok
    f_med = float(np.median(f_px_s))
    a_med = float(np.median(alpha_s))
    sc_med = np.median(sc_s, axis=0)
    ph_med = problem.phases(x_med[None])[0]
    rows = []
    used_iter = iter(used)
    cameras = []
    images_block = []
    for j, p in enumerate(per):
        s_all, ok = p["s"], p["ok"]
        cam = CameraModel(centre_x_px=p["ox"] + sc_med[j] * math.cos(p["roll"]),
                          centre_y_px=p["oy"] + sc_med[j] * math.sin(p["roll"]),
                          roll_rad=p["roll"], f_px=f_med, alpha=a_med)
        cameras.append(cam)
        cx_s = p["ox"] + sc_s[:, j] * math.cos(p["roll"])
        cy_s = p["oy"] + sc_s[:, j] * math.sin(p["roll"])
        pan_est = (None if p["pan"] is None else float(p["pan"]))
        images_block.append({"image": p["name"], "centre_x_px": estimate(cx_s),
                             "centre_y_px": estimate(cy_s), "roll_deg": math.degrees(p["roll"]),
                             "phase_deg": math.degrees(float(ph_med[j])), "pan_deg": pan_est})
        for e in range(s_all.size):
            row = {"image": p["name"], "channel": p["channel"], "s_px": float(s_all[e]),
                   "sigma_px": float(p["sg"][e]), "k": pd.NA, "azimuth_deg": np.nan,
                   "theta_deg": np.nan, "r_px": np.nan, "residual_px": np.nan, "used": False}
            if ok[e]:
                phi = ph_med[j] + geo.square_rad * p["k"][e]
                th = float(_signed_theta(phi, geo.table_radius_mm, geo.pupil_offset_mm))
                s_pred = sc_med[j] - float(radius(th, f_med, a_med))
                az = phi + (math.radians(p["pan"]) if p["pan"] is not None else 0.0)
                row.update(k=int(p["k"][e]), azimuth_deg=math.degrees(az),
                           theta_deg=abs(math.degrees(th)), r_px=abs(s_all[e] - sc_med[j]),
                           residual_px=float(s_all[e] - s_pred), used=bool(next(used_iter)))
            rows.append(row)
    edges = pd.DataFrame(rows, columns=["k", "azimuth_deg", "theta_deg", "r_px", "sigma_px",
                                        "residual_px", "used", "image", "channel", "s_px"])
    edges["k"] = edges["k"].astype("Int64")
    n_edges_used = int(used.sum())
    res_used = edges.loc[edges["used"], "residual_px"].to_numpy(float)
    rms = float(np.sqrt(np.mean(res_used**2))) if res_used.size else 0.0
    # quality gate: a mis-indexed tape (squares counted wrongly across gaps) leaves
    # residuals of a good part of a square; real edge noise is hundredths of a pixel
    square_px = abs(f_med) * geo.square_rad
    if rms > MAX_RMS_SQUARES * square_px or not np.isfinite(rms):
        names_txt = ", ".join(p["name"] for p in per)
        raise StageError(f"{names_txt}: the tape's edges do not fit the mapping model (rms "
                         f"residual {rms:.2f} px where a square is {square_px:.1f} px, "
                         f"{n_edges_used} edges used): the squares could not be indexed "
                         "reliably")
    # the picture reaches at least the farthest indexed edge (used by the fit or not)
    th_idx = edges["theta_deg"].to_numpy(float)
    reach_deg = float(np.nanmax(th_idx)) if np.isfinite(th_idx).any() else 0.0

    # --- derived quantities
    sq = geo.square_rad
    g = lambda th, a: np.asarray(radius(th, 1.0, a))  # noqa: E731
    comp_sq = (g(math.pi / 2, alpha_s) - g(math.pi / 2 - sq, alpha_s)) / (
        g(sq / 2, alpha_s) - g(-sq / 2, alpha_s))
    comp_der = np.asarray(radius_derivative(math.pi / 2, 1.0, alpha_s))
    # c = f/α is given where α > 0; where the 95 % interval of α reaches 0 (near f-theta,
    # the edges fix α·|α|, not α), c is unbounded and given as null, like the paper's "—"
    a_lo95 = float(np.quantile(alpha_s, 0.025))
    if a_med > 0 and a_lo95 > 0:
        c_est = estimate(f_mm_s / alpha_s)
    else:
        c_est = None
        if a_med > 0:
            notes.append(f"α's 95 % interval reaches {a_lo95:.4f} ≤ 0, where c = f/α is "
                         "unbounded: c_mm is null")
    # the last edge found is usually inside the field stop by up to a square: a value
    # is given when the used edges come within one square of the angle
    if field_reach_deg is None and picture_extent_px is not None:
        ends = []
        for j, ext in enumerate(picture_extent_px):
            if ext is None or j >= len(sc_med):
                continue
            lo, hi = ext
            r_end = max(sc_med[j] - lo, hi - sc_med[j])
            th_end = float(theta_from_radius(r_end, f_med, a_med))
            ends.append(math.degrees(th_end) if math.isfinite(th_end)
                        else math.degrees(max_theta(a_med)))
        if ends:
            field_reach_deg = max(ends)
    # (a picture whose stop is at the angle itself reaches it: 0.1° for the rim's blur)
    reach_tol = math.degrees(sq) if field_reach_deg is None else 0.1
    reach_cmp = reach_deg if field_reach_deg is None else float(field_reach_deg)
    block: dict[str, Any] = {
        "focal_length_mm": estimate(f_mm_s),
        "alpha": estimate(alpha_s),
        "c_mm": c_est,
        "compression_90": {"square": estimate(comp_sq) if reach_cmp >= 90 - reach_tol else None,
                           "derivative": estimate(comp_der)},
        "edges_used": n_edges_used,
        "edge_residual_rms_px": rms,
        "edges": "edges.csv",
        "lateral_color_mm": {f"{a:g}": None for a in angles_deg},
        "reach_deg": reach_deg,
        "field_reach_deg": reach_cmp,
        "noise_scale": estimate(lam_s),
        "converged": converged,
        "tau": float(tau) if np.isfinite(tau) else float(total),
        "n_steps": int(total),
        "images": images_block,
    }
    if reach_cmp < 90 - reach_tol:
        notes.append(f"the field reaches {reach_cmp:.1f}° only: compression_90.square is "
                     "null and the derivative is extrapolated")
    elif reach_deg < 90:
        notes.append(f"the last used edge is at {reach_deg:.1f}°: the model is extrapolated "
                     "to 90° for compression_90")
    a_ci = block["alpha"]["ci95"]
    if a_ci[1] - a_ci[0] > 0.2:
        notes.append(f"α is poorly constrained by these edges (95 % interval {a_ci[0]:.3f} to "
                     f"{a_ci[1]:.3f})")
    setup = dict(pixel_pitch_mm=float(pixel_pitch_mm), table_radius_mm=float(table_radius_mm),
                 square_deg=float(square_deg), pupil_offset_mm=float(pupil_offset_mm),
                 rotations_deg=rotations, images=[p["name"] for p in per],
                 phases_rad=[float(v) for v in ph_med], s_c_px=[float(v) for v in sc_med],
                 seed=seed, acceptance=acc, centre_prior_px=centre_prior_px,
                 reach_cmp_deg=reach_cmp, reach_tol_deg=reach_tol, n_walkers=n_walkers,
                 fit_seconds=time.perf_counter() - t0)
    post = MappingPosterior(param_names=tuple(names), samples=samples, converged=converged,
                            tau=float(tau), n_steps=int(total), cameras=tuple(cameras),
                            edges=edges, block=block, notes=tuple(notes), setup=setup)
    if red_sets is not None and blue_sets is not None:
        lc, lc_notes, lc_edges = _lateral(post, red_sets, blue_sets, angles_deg=angles_deg,
                                          seed=seed, n_steps=n_steps, n_burn=n_burn,
                                          max_steps=max_steps)
        block["lateral_color_mm"] = lc
        edges = pd.concat([edges, lc_edges], ignore_index=True)
        edges["k"] = edges["k"].astype("Int64")
        post = MappingPosterior(param_names=post.param_names, samples=samples,
                                converged=converged, tau=post.tau, n_steps=post.n_steps,
                                cameras=post.cameras, edges=edges, block=block,
                                notes=tuple(notes + lc_notes), setup=setup)
    return post


def _channel_fit(post: MappingPosterior, sets, *, seed, n_steps, n_burn, max_steps):
    """Posterior of r(θ) for one colour channel with the phases fixed to green's."""
    st = post.setup
    geo = _Geometry(math.radians(st["square_deg"]), st["table_radius_mm"], st["pupil_offset_mm"])
    names = list(st["images"])
    ys, sgs, ks, imgs, rows = [], [], [], [], []
    for es in sets:
        name, s, sg, pol, _roll, _ox, _oy = _edge_arrays(es, len(rows))
        if name not in names:
            continue
        j = names.index(name)
        x = np.array([post.cameras[j].f_px, post.cameras[j].alpha, st["s_c_px"][j],
                      st["phases_rad"][j]])
        fin = np.isfinite(s) & np.isfinite(sg) & (sg > 0)
        pol_i = np.sign(pol).astype(int)
        pol_i[~fin] = 0
        k, ok = _assign(np.where(fin, s, 1e12), pol_i, x, geo,
                        -int(np.ceil(math.pi / geo.square_rad)) - 2,
                        int(np.ceil(math.pi / geo.square_rad)) + 2)
        ok &= fin
        ys.append(s[ok])
        sgs.append(sg[ok])
        ks.append(k[ok])
        imgs.append(np.full(int(ok.sum()), j))
        rows.append((name, str(getattr(es, "channel", "")), s, sg, k, ok, j))
    if not rows or sum(len(v) for v in ys) < 4:
        return None, rows
    y, sig, kk, img = (np.concatenate(v) for v in (ys, sgs, ks, imgs))
    present = sorted(set(img.tolist()))
    remap = {j: n for n, j in enumerate(present)}
    img_c = np.array([remap[j] for j in img])
    fixed = np.array([st["phases_rad"][j] for j in present])
    n_img = len(present)
    f_px0 = post.cameras[0].f_px
    a0 = post.cameras[0].alpha
    th0 = _signed_theta(fixed[img_c] + geo.square_rad * kk, geo.table_radius_mm,
                        geo.pupil_offset_mm)
    th1 = _signed_theta(fixed[img_c] + geo.square_rad * (kk + 1), geo.table_radius_mm,
                        geo.pupil_offset_mm)
    width = np.maximum(np.abs(np.asarray(radius(th1, f_px0, a0)) - np.asarray(
        radius(th0, f_px0, a0))) * OUTLIER_WIDTH_SQUARES, 1e-3)
    problem = _Problem(y, sig, img_c, kk, np.ones(y.size), width, geo, n_img,
                       np.zeros((n_img, 0)), np.zeros(n_img), np.zeros(0), fixed_phases=fixed,
                       centre_prior_px=st.get("centre_prior_px"))
    # start: α from green, λ from a quick profile
    grid = np.linspace(-3, 3, 25)
    lp = problem.log_prob(np.column_stack([np.full(grid.size, a0), grid]))
    x0 = np.array([a0, grid[int(np.argmax(lp))]])
    a_sd = max(float(np.diff(post.block["alpha"]["ci68"])[0]) / 2, 1e-4)
    cov = np.diag([a_sd**2 * 4, 0.05])
    flat, tau, total, conv, _acc = _sample(problem, x0, cov, seed=seed, n_walkers=None,
                                           n_burn=n_burn, n_steps=n_steps, max_steps=max_steps)
    rng = np.random.default_rng(seed + 7)
    f_px, sc = problem.draw_linear(flat, rng)
    pr, _ = problem.responsibilities(np.median(flat, axis=0))
    sc_med = {j: float(np.median(sc[:, remap[j]])) for j in present}
    return dict(f_mm=f_px * st["pixel_pitch_mm"], alpha=flat[:, 0], converged=conv, tau=tau,
                n_steps=total, used=pr > 0.5, f_px_med=float(np.median(f_px)),
                alpha_med=float(np.median(flat[:, 0])), sc_med=sc_med), rows


def _lateral(post, red_sets, blue_sets, *, angles_deg, seed, n_steps, n_burn, max_steps):
    notes: list[str] = []
    fits = {}
    tables = []
    for ch, sets, sd in (("red", red_sets, seed + 101), ("blue", blue_sets, seed + 202)):
        fit, rows = _channel_fit(post, list(sets), seed=sd, n_steps=n_steps, n_burn=n_burn,
                                 max_steps=max_steps)
        fits[ch] = fit
        if fit is None:
            notes.append(f"lateral colour: too few {ch} edges could be indexed")
        elif not fit["converged"]:
            notes.append(f"lateral colour: the {ch} posterior did not converge "
                         f"(tau {fit['tau']:.1f}, {fit['n_steps']} steps)")
        used_iter = iter(fit["used"]) if fit is not None else iter(())
        st = post.setup
        sq = math.radians(st["square_deg"])
        for name, chan, s, sg, k, ok, j in rows:
            pan = st["rotations_deg"][st["images"].index(name)] if st["rotations_deg"] else None
            for e in range(s.size):
                row = {"image": name, "channel": chan or ch, "s_px": float(s[e]),
                       "sigma_px": float(sg[e]), "k": pd.NA, "azimuth_deg": np.nan,
                       "theta_deg": np.nan, "r_px": np.nan, "residual_px": np.nan,
                       "used": False}
                if ok[e]:
                    phi = st["phases_rad"][j] + sq * int(k[e])
                    th = float(_signed_theta(phi, st["table_radius_mm"], st["pupil_offset_mm"]))
                    row.update(k=int(k[e]), used=bool(next(used_iter, False)),
                               azimuth_deg=math.degrees(phi) + (pan or 0.0),
                               theta_deg=abs(math.degrees(th)))
                    if fit is not None and j in fit["sc_med"]:
                        s_c = fit["sc_med"][j]
                        pred = s_c - float(radius(th, fit["f_px_med"], fit["alpha_med"]))
                        row.update(r_px=abs(float(s[e]) - s_c), residual_px=float(s[e]) - pred)
                tables.append(row)
    out = {f"{a:g}": None for a in angles_deg}
    if fits.get("red") is not None and fits.get("blue") is not None:
        rng = np.random.default_rng(seed + 303)
        red, blue = fits["red"], fits["blue"]
        n = min(red["alpha"].size, blue["alpha"].size)
        ir = rng.permutation(red["alpha"].size)[:n]
        ib = rng.permutation(blue["alpha"].size)[:n]
        reach = post.setup["reach_cmp_deg"]
        tol = post.setup["reach_tol_deg"]
        for a in angles_deg:
            if reach < a - tol:
                continue
            th = math.radians(a)
            dr = (np.asarray(radius(th, red["f_mm"][ir], red["alpha"][ir]))
                  - np.asarray(radius(th, blue["f_mm"][ib], blue["alpha"][ib])))
            out[f"{a:g}"] = estimate(dr)
    cols = ["k", "azimuth_deg", "theta_deg", "r_px", "sigma_px", "residual_px", "used",
            "image", "channel", "s_px"]
    return out, notes, pd.DataFrame(tables, columns=cols)


def lateral_color(green: MappingPosterior, red_sets: Sequence[Any], blue_sets: Sequence[Any],
                  *, angles_deg: Sequence[float] = (80.0, 88.0, 90.0), seed: int = 0,
                  n_steps: int = 80, n_burn: int = 60,
                  max_steps: int = 4000) -> dict[str, dict | None]:
    """Red-minus-blue image radius (mm) at field angles, from the same images' colour edges.

    The red and blue edges are indexed by the green posterior's predicted positions, and
    each channel gets its own posterior of (f, α, s_c) with the phases fixed to green's
    median (the tape does not move between channels, and a common phase cancels in the
    difference). Returns ``{"80": E, "88": E, "90": E}``; None where the measured field
    does not reach the angle (as for compression_90.square) or a channel has too few edges.
    """
    out, _notes, _tab = _lateral(green, red_sets, blue_sets, angles_deg=angles_deg, seed=seed,
                                 n_steps=n_steps, n_burn=n_burn, max_steps=max_steps)
    return out
