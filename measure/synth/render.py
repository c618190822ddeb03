"""The irradiance of one frame: the lens's falloff, stop and aperture times the scene's
radiance, sampled and anti-aliased (:func:`render_linear`).

Scene, lens and camera follow docs/conventions.md. A frame is rendered at s×s supersampling
with analytic anti-aliasing of every hard boundary inside each sub-sample (checker edges,
the tape's top and bottom, the field stop), blurred by a Gaussian PSF on the supersampled
grid, and box-averaged down to sensor pixels; the result is the noise-free image
irradiance per channel. :mod:`measure.synth.exposure` turns irradiance into the codes a
file holds and :mod:`measure.synth.session` writes a whole session.

Because all edges are anti-aliased analytically and the PSF (Gaussian ⊗ pixel box) is
symmetric, the half-level crossing of a rendered checker edge lies at the analytic
position of :func:`measure.synth.truths.edge_truth` (to well below 0.01 px for noise-free
images).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from measure.model import radius_derivative
from measure.synth.camera import Camera, camera_model, forward_left_up, to_world
from measure.synth.common import DEG, SynthError, aperture_gain
from measure.synth.coverage import box_coverage
from measure.synth.lens import Lens
from measure.synth.psf import pixel_kernel
from measure.synth.scene import Scene, WallField, bracket_radiance, tape_radiance, wall_radiance

__all__ = ["render_linear"]


def render_linear(kind: str, lens: Lens, camera: Camera, scene: Scene, *, pan_deg: float = 0.0,
                  rng: np.random.Generator | None = None,
                  channels: Sequence[str] = ("red", "green", "blue"),
                  band_rows: int = 48) -> dict[str, np.ndarray]:
    """Noise-free image irradiance of one frame, per channel.

    Parameters
    ----------
    kind : {"mapping", "wall", "bracket"}
        The checker tape on the table rim, the gray wall, or the bracket target.
    lens, camera, scene : Lens, Camera, Scene
    pan_deg : float
        Camera pan (world azimuth of its axis, positive to its left), degrees.
    rng : numpy.random.Generator, optional
        Unused (the irradiance is deterministic); accepted for symmetry with
        :func:`measure.synth.exposure.capture`.
    channels : sequence of str
        Any of "red", "green", "blue".
    band_rows : int
        Output rows rendered per band (memory bound; the PSF halo is added per band).

    Returns
    -------
    dict of str → ndarray, shape (height_px, width_px), float64
        Irradiance E = L·F(θ)·(5.6/N)² (relative units; 0 outside the field stop).
    """
    del rng
    s = int(camera.supersample)
    sig = camera.blur_sigma_px * s
    halo = math.ceil(4 * sig / s) + 1 if sig > 0 else 0
    H, W = camera.height_px, camera.width_px
    wall = WallField(scene)
    pan = pan_deg * DEG
    k_pix = pixel_kernel(sig, s)
    out = {}
    for ch in channels:
        model = camera_model(lens, camera, channel=ch)
        img = np.empty((H, W))
        for r0 in range(0, H, band_rows):
            r1 = min(H, r0 + band_rows)
            a0, a1 = max(0, r0 - halo), min(H, r1 + halo)
            band = _render_band(kind, lens, scene, model, a0, a1, W, s, pan, wall, sig, k_pix,
                                halo)
            img[r0:r1] = band[r0 - a0:r0 - a0 + (r1 - r0)]
        # pixels beyond the model's largest radius (f/α for α > 0) receive no light
        out[ch] = np.nan_to_num(img, nan=0.0, posinf=0.0, neginf=0.0)
    return out


def _render_band(kind, lens, scene, model, a0, a1, W, s, pan, wall, sig, k_pix, halo):
    """Rows a0..a1 of the blurred, box-averaged frame, shape (a1 − a0, W).

    Sampled once per pixel first; pixels near a hard boundary (tape, field stop) are then
    rendered at all s×s sub-sample centres, smooth ones keep their pixel-centre value (the
    difference is the field's curvature × 1/24 px², far below the noise). The result is
    exactly that of blurring the s×s grid (Gaussian σ·s) and box-averaging it, computed as
    the pixel-grid kernel on the smooth part plus the supersampled blur of the (sparse)
    corrections in column windows."""
    from scipy.ndimage import correlate1d, gaussian_filter

    yy, xx = np.mgrid[a0:a1, 0:W]                       # numpy (row, col) = (y, x)
    pix, near = _render_samples(kind, lens, scene, model, xx.ravel().astype(np.float64),
                                yy.ravel().astype(np.float64), pan, wall, 1.0)
    pix = pix.reshape(a1 - a0, W)
    out = pix
    if k_pix.size > 1:
        out = correlate1d(correlate1d(pix, k_pix, axis=0, mode="nearest"), k_pix, axis=1,
                          mode="nearest")
    if s == 1:
        return out
    near = near.reshape(a1 - a0, W)
    grow = near.copy()   # widen by one pixel (a boundary may sit in a neighbour's box edge)
    grow[1:] |= near[:-1]
    grow[:-1] |= near[1:]
    grow[:, 1:] |= near[:, :-1]
    grow[:, :-1] |= near[:, 1:]
    ii, jj = np.nonzero(grow)
    if ii.size == 0:
        return out
    offs = (np.arange(s) + 0.5) / s - 0.5
    shape = (ii.size, s, s)                              # (pixel, sub-row, sub-col)
    ys = np.broadcast_to((a0 + ii)[:, None, None] + offs[None, :, None], shape)
    xs = np.broadcast_to(jj[:, None, None] + offs[None, None, :], shape)
    vals, _ = _render_samples(kind, lens, scene, model, xs.ravel(), ys.ravel(), pan, wall,
                              1.0 / s)
    corr = vals.reshape(shape) - pix[ii, jj][:, None, None]
    pad = 2 * halo + 1
    for c0, c1 in _runs(np.unique(jj), 2 * pad):
        w0, w1 = max(0, c0 - pad), min(W, c1 + pad)
        d4 = np.zeros((a1 - a0, s, w1 - w0, s))
        sel = (jj >= c0) & (jj < c1)
        d4[ii[sel], :, jj[sel] - w0, :] = corr[sel]
        d = d4.reshape((a1 - a0) * s, (w1 - w0) * s)
        if sig > 0:
            d = gaussian_filter(d, sig, mode="nearest", truncate=4.0)
        out[:, w0:w1] += d.reshape(a1 - a0, s, w1 - w0, s).mean(axis=(1, 3))
    return out


def _render_samples(kind, lens, scene, model, xs, ys, pan_rad, wall, sample_px):
    """Irradiance at flat arrays of sample centres (xs, ys) (sensor px), each sample a box
    of side ``sample_px``; also returns which samples lie near a hard boundary.

    Anti-aliasing widths are the size of one sample in the coordinate of each boundary:
    analytic for the field stop (dθ = sample/r′(θ)), central differences of the
    ray-cylinder hit for the tape (on the samples near the tape only).

    Returns
    -------
    E : ndarray, shape of xs
    near : ndarray of bool, shape of xs
        Within a few samples of the field stop or of the tape.
    """
    out = np.zeros(xs.shape)
    near_out = np.zeros(xs.shape, bool)
    with np.errstate(invalid="ignore"):
        theta_all = model.field_angle(xs, ys)
    stop_rad = lens.field_stop_deg * DEG
    fin = np.isfinite(theta_all)
    dth_all = np.full(xs.shape, np.inf)
    dth_all[fin] = sample_px / (np.abs(radius_derivative(theta_all[fin], model.f_px,
                                                         model.alpha)) + 1e-300)
    near_out[~fin] = True
    near_out[fin] = np.abs(theta_all[fin] - stop_rad) < 3 * dth_all[fin]
    sel = fin & (theta_all - dth_all < stop_rad)
    if not sel.any():
        return out, near_out
    xs, ys, theta, dth = xs[sel], ys[sel], theta_all[sel], dth_all[sel]
    stop = box_coverage(-np.inf, stop_rad, theta, dth)
    fwd, left, up = forward_left_up(model, xs, ys, theta)
    if any(lens.falloff_decentre_px):
        m2 = replace(model, centre_x_px=model.centre_x_px + lens.falloff_decentre_px[0],
                     centre_y_px=model.centre_y_px + lens.falloff_decentre_px[1])
        with np.errstate(invalid="ignore"):
            th_f = m2.field_angle(xs, ys)
        th_f = np.where(np.isfinite(th_f), th_f, stop_rad)
    else:
        th_f = theta
    falloff = np.nan_to_num(lens.relative_illumination(th_f), nan=0.0)
    aperture = aperture_gain(lens.f_number)
    radiance, near_tape = _scene_radiance(kind, scene, model, xs, ys, (fwd, left, up), pan_rad,
                                          wall, sample_px)
    if near_tape is not None:
        near_out[np.flatnonzero(sel)[near_tape]] = True
    out[sel] = radiance * falloff * stop * aperture
    return out, near_out


def _scene_radiance(kind, scene, model, xs, ys, rays, pan_rad, wall, sample_px):
    """The scene's radiance along the level-frame ``rays`` (forward, left, up) of the samples
    at (xs, ys), and (for the tape) which samples lie near one of its boundaries."""
    fwd, left, up = rays
    if kind == "mapping":
        return tape_radiance(scene, model, xs, ys, fwd, left, up, pan_rad, wall, sample_px)
    if kind == "wall":
        return wall_radiance(scene, to_world(fwd, left, up, pan_rad), wall), None
    if kind == "bracket":
        return bracket_radiance(scene, to_world(fwd, left, up, pan_rad), wall), None
    raise SynthError(f"kind must be mapping, wall or bracket (got {kind!r})")


def _runs(cols: np.ndarray, gap: int) -> list[tuple[int, int]]:
    """Contiguous [start, stop) runs of sorted unique ``cols`` merged across gaps < gap."""
    if cols.size == 0:
        return []
    breaks = np.nonzero(np.diff(cols) >= gap)[0]
    starts = np.concatenate([[cols[0]], cols[breaks + 1]])
    stops = np.concatenate([cols[breaks], [cols[-1]]]) + 1
    return list(zip(starts.tolist(), stops.tolist(), strict=True))
