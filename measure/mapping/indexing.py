"""Edge indexing: every tape edge of every image labelled with its square k (table azimuth).

Per image: seed from the spacing near s = 0, grow outward by local extrapolation (gaps and
strays skipped), then alternate a robust least-squares fit of the physical model with
reassignment of every edge to its nearest predicted position (:func:`index_edges`). Across
images: images whose pans are known share one pattern phase φ₀, so their labels are
shifted to one numbering (:func:`share_known_pans`), and :func:`phase_layout` says which
phase parameter each image's phase is made of.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from measure.errors import StageError
from measure.mapping.forward import ALPHA_BOUNDS, Geometry, predict, signed_theta
from measure.numerics import least_squares

__all__ = ["MATCH_TOLERANCE_SQUARES", "PhaseLayout", "assign", "edge_arrays", "index_edges",
           "index_images", "phase_layout", "share_known_pans"]

MATCH_TOLERANCE_SQUARES = 0.3      # an edge is indexed to k within this fraction of a square
#: The start's centre prior (px about the EdgeSet's origin), as the posterior's: near f-theta
#: (α ≈ 0, pupil at the table's centre) s_c, the phase and a shift of every label are one
#: direction, and without it the fit wandered along it (issue 19: s_c +1014 px, labels 43
#: squares off, the mapping failed; smaller drifts published θ tens of degrees wrong).
START_CENTRE_PRIOR_PX = 10.0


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


def _local_poly(ms, ss, mt: int, deg: int) -> tuple[float, float]:
    """The least-squares polynomial of degree 1 or 2 through the points (m, s), its value
    and its |slope| at ``mt``: ``np.polyfit``'s fit to rounding, in plain floats (the walk
    asks for one at every step; np.polyfit's own checks and scaling were 60 % of it)."""
    n = len(ms)
    m_bar = sum(ms) / n
    x = [m - m_bar for m in ms]
    y_bar = sum(ss) / n
    y = [v - y_bar for v in ss]
    sxx = sum(v * v for v in x)
    sxy = sum(a * b for a, b in zip(x, y, strict=True))
    xt = mt - m_bar
    if deg == 1:
        slope = sxy / sxx
        return y_bar + slope * xt, abs(slope)
    # centred: s = y_bar + c0 + c1·x + c2·x², normal equations in (c0, c1, c2)
    s3 = sum(v**3 for v in x)
    s4 = sum(v**4 for v in x)
    sx2y = sum(a * a * b for a, b in zip(x, y, strict=True))
    # Cramer on the rows [n, 0, sxx | 0], [0, sxx, s3 | sxy], [sxx, s3, s4 | sx2y]
    det = n * (sxx * s4 - s3 * s3) - sxx**3
    c0 = sxx * (sxy * s3 - sxx * sx2y) / det
    c1 = (n * (sxy * s4 - s3 * sx2y) - sxx * sxx * sxy) / det
    c2 = n * (sxx * sx2y - sxy * s3) / det
    return y_bar + c0 + c1 * xt + c2 * xt * xt, abs(c1 + 2.0 * c2 * xt)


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
        ms, ss = [0], [float(s[seed])]
        cur = 0
        while True:
            found = False
            for step in range(1, max_gap + 1):
                mt = cur + direction * step
                if len(ms) >= 4:
                    pred, loc = _local_poly(ms[-6:], ss[-6:], mt, 2 if len(ms) >= 5 else 1)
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
                        ss.append(float(s[j]))
                        cur = mt
                        found = True
                        break
                if direction * (pred - (s.max() if direction > 0 else s.min())) > loc:
                    break                     # predicted beyond the last edge
            if not found:
                break
    ok = m != np.iinfo(np.int64).min
    return m, ok


def assign(s, pol, x, geo: Geometry, kmin: int, kmax: int):
    """Label every edge with the nearest predicted k (within tolerance, parity-consistent)."""
    k_all = np.arange(kmin, kmax + 1)
    pred = predict(k_all, x, geo)
    good = np.isfinite(pred)
    if x[1] > 0:
        th = np.abs(signed_theta(x[3] + geo.square_rad * k_all, geo.table_radius_mm,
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


def _alpha_of(q: float) -> float:
    """α from q = α·|α|, the variable the indexing fit moves (see :func:`_ls_one`)."""
    return math.copysign(math.sqrt(abs(q)), q)


def _ls_one(s, sig, k, x0, geo: Geometry, fixed_phase: float | None = None):
    """Robust least squares of (f_px, α, s_c, phase) for one image; returns x, z-scores.

    The fit moves q = α·|α| in α's place: the mapping depends on α through q (the radius is
    f·θ·S(q·θ²), measure.model), so at α = 0, where every start begins, ∂r/∂α vanishes and
    a Gauss–Newton step cannot tell which way α goes; ∂r/∂q does not vanish. The optimum is
    the same point."""
    def unpack(p):
        return (p[0], _alpha_of(p[1]), p[2], fixed_phase if fixed_phase is not None else p[3])

    def res(p):
        return (s - predict(k, unpack(p), geo)) / sig

    def res_prior(p):  # the centre prior as one more residual (in z units)
        return np.append(res(p), p[2] / START_CENTRE_PRIOR_PX)

    p0 = list(x0) if fixed_phase is None else list(x0[:3])
    q_lo, q_hi = (a * abs(a) for a in ALPHA_BOUNDS)
    lo = [1e-9, q_lo, -np.inf] + ([-np.inf] if fixed_phase is None else [])
    hi = [np.inf, q_hi, np.inf] + ([np.inf] if fixed_phase is None else [])
    a0 = float(np.clip(p0[1], ALPHA_BOUNDS[0] + 1e-6, ALPHA_BOUNDS[1] - 1e-6))
    p0[1] = a0 * abs(a0)
    sc = float(np.median(np.abs(res(np.array(p0)))))
    sol = least_squares(res_prior, p0, bounds=(lo, hi), loss="soft_l1",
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
    geo = Geometry(math.radians(square_deg), table_radius_mm, pupil_offset_mm)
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
        k_new, ok_new = assign(s, pol, x, geo, -span, span)
        if ok_new.sum() < 3:
            break
        if np.array_equal(ok_new, ok) and np.array_equal(k_new[ok_new], k[ok]):
            break
        k, ok = k_new, ok_new
    if ok.sum() < 3:
        raise StageError(f"{image}: fewer than 3 tape edges could be indexed")
    return k, ok, x



def edge_arrays(es, idx: int):
    """The fields of one EdgeSet as arrays: name, s, sigma, polarity, roll, origin x, y."""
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


def index_images(edge_sets, rotations, *, pixel_pitch_mm: float, geo: Geometry,
                 notes: list[str]) -> list[dict[str, Any]]:
    """Index every image's edges; an image that cannot be indexed is left out (noted)
    unless it is the only one. Returns one dict per kept image (name, s, sg, pol, roll,
    ox, oy, k, ok, x = least-squares (f_px, α, s_c, phase), pan, channel)."""
    per = []
    for i, es in enumerate(edge_sets):
        name, s, sg, pol, roll, ox, oy = edge_arrays(es, i)
        finite = np.isfinite(s) & np.isfinite(sg) & (sg > 0)
        if (~finite).any():
            notes.append(f"{name}: {int((~finite).sum())} edges with non-finite position or "
                         "sigma ignored")
        try:
            k, ok, x = index_edges(s[finite], pol[finite], sg[finite],
                                   pixel_pitch_mm=pixel_pitch_mm,
                                   table_radius_mm=geo.table_radius_mm,
                                   square_deg=math.degrees(geo.square_rad),
                                   pupil_offset_mm=geo.pupil_offset_mm, image=name)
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
    return per


def share_known_pans(per: list[dict[str, Any]], geo: Geometry, notes: list[str]) -> None:
    """Images of known pan share φ₀: shift their labels to the first one's numbering (in
    place); an image whose pan disagrees with its tape phase is treated as unknown."""
    known = [p for p in per if p["pan"] is not None]
    if not known:
        return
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


@dataclass(frozen=True)
class PhaseLayout:
    """How each image's phase is made of the sampled phase parameters.

    phase_i = (phase_map @ params)_i + phase_off_i; ``centre`` holds each parameter's
    least-squares value (the centre of its prior window), ``names`` their column names.
    """

    phase_map: np.ndarray      # (n_img, n_phase)
    phase_off: np.ndarray      # (n_img,)
    centre: np.ndarray         # (n_phase,)
    names: tuple[str, ...]

    @property
    def n_phase(self) -> int:
        return self.phase_map.shape[1]


def phase_layout(per: list[dict[str, Any]]) -> PhaseLayout:
    """One φ₀ for all images of known pan (phase = φ₀ − pan), one free phase per other."""
    n_img = len(per)
    known = [p for p in per if p["pan"] is not None]
    cols, centre, names = [], [], []
    phase_map = np.zeros((n_img, 0))
    phase_off = np.zeros(n_img)
    if known:
        phase_map = np.array([[1.0 if p["pan"] is not None else 0.0] for p in per])
        phase_off = np.array([-math.radians(p["pan"]) if p["pan"] is not None else 0.0
                              for p in per])
        centre.append(known[0]["x"][3] + math.radians(known[0]["pan"]))
        names.append("phi0_rad")
    for j, p in enumerate(per):
        if p["pan"] is None:
            col = np.zeros(n_img)
            col[j] = 1.0
            cols.append(col)
            centre.append(p["x"][3])
            names.append(f"phase_rad[{j}]")
    if cols:
        phase_map = np.column_stack([phase_map, *cols]) if phase_map.size else np.column_stack(cols)
    return PhaseLayout(phase_map, phase_off, np.array(centre), tuple(names))
