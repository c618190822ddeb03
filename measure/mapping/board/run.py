"""The board measurement end to end: detect, refine, fit, choose the radial terms by
held-out error, sample the posterior, compare with OpenCV (docs/boards.md)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np
import pandas as pd

from measure.errors import ManifestError, StageError
from measure.mapping.board.detect import BoardTarget, detect_board, probe_board_size
from measure.mapping.board.fit import (
    BoardData,
    BoardFit,
    BoardPosterior,
    fit_intrinsics,
    heldout,
    intrinsic_names,
    project_board,
    sample_posterior,
)
from measure.mapping.board.opencv_compare import OpenCVFisheye, opencv_fisheye
from measure.mapping.board.refine import refine_corners
from measure.model import radius
from measure.results import estimate

__all__ = ["MIN_VIEWS", "BoardError", "BoardMapping", "TargetMismatch", "measure_boards"]

MIN_VIEWS = 3
REGRID_PX = 1.0          # corners this far (px) from the fitted grid are measured again there
MODEL_GAIN = 0.01        # a radial term is kept only if it lowers the held-out rms by > 1 %
OUTLIER_P = 0.5          # posterior outlier probability above which a corner is flagged
LARGE_RESIDUAL_PX = 3.0  # the research's outlier rule, for comparisons across methods


class BoardError(StageError):
    """The board pictures cannot give a mapping (too few views show the board)."""


class TargetMismatch(ManifestError):
    """The session's ``[target]`` does not describe the board in the pictures."""


@dataclass(frozen=True)
class BoardMapping:
    """The mapping measured from planar-board pictures.

    Attributes
    ----------
    block : dict
        The ``mapping`` block of results.json, with ``board`` (../shared/CONTRACT.md).
    table : pandas.DataFrame
        One row per corner (``board.csv``): view, corner id, detector and refined
        positions, standard error, field angle, residuals (train and held-out) of ours and
        of OpenCV, outlier probability and flag.
    fit : BoardFit
        The least-squares fit of the chosen model.
    posterior : BoardPosterior
    opencv : OpenCVFisheye
    models : dict
        Per candidate model (``"alpha"``, ``"alpha+k1"``, …): train and held-out rms, px,
        and its least-squares intrinsics.
    views_skipped : tuple of str
        Pictures where the board was not found.
    notes : tuple of str
    """

    block: dict[str, Any]
    table: pd.DataFrame
    fit: BoardFit
    posterior: BoardPosterior
    opencv: OpenCVFisheye
    models: dict[str, dict[str, float]]
    views_skipped: tuple[str, ...]
    notes: tuple[str, ...] = field(default_factory=tuple)


def _rms(res) -> float:
    res = np.asarray(res)
    ok = np.all(np.isfinite(res), axis=1)
    return float(np.sqrt(np.mean(np.sum(res[ok] ** 2, axis=1)))) if ok.any() else float("nan")


def _detect_all(images, target):
    """Detections of the views that show the board, and the names of those that do not."""
    found, skipped = [], []
    for name, img in images:
        d = detect_board(img, target, name=name)
        (found if d is not None else skipped).append(d if d is not None else name)
    if len(found) >= MIN_VIEWS:
        return found, skipped
    probed = [(probe_board_size(img, target), name)
              for name, img in [(n, i) for n, i in images if n in skipped][:3]]
    probed = [(s, n) for s, n in probed if s is not None]
    if probed:   # the largest board found (a detector may also find part of a board)
        size, name = max(probed, key=lambda p: p[0][0] * p[0][1])
        nx, ny = target.inner_corners
        size = tuple(sorted(size, reverse=nx >= ny))     # the target's orientation
        raise TargetMismatch(
            f"target.inner_corners = {list(target.inner_corners)} contradicts the board "
            f"in {name}, which has {size[0]} x {size[1]} inner corners")
    raise BoardError(f"too few board views: {len(found)} of {len(images)} pictures show the "
                     f"{target.inner_corners[0]} x {target.inner_corners[1]} board (need "
                     f"{MIN_VIEWS}); not found in " + ", ".join(skipped[:6]))


def _circle(images, circle):
    """The image circle (cx, cy, R) from the per-pixel maximum of the pictures."""
    if circle is not None:
        return tuple(float(v) for v in circle)
    from measure.mapping.geometry import find_image_circle

    stack = np.max(np.stack([np.asarray(i, np.float32) for _, i in images]), axis=0)
    plane = SimpleNamespace(data=stack, valid=None, x0_px=0.0, y0_px=0.0, step_px=1.0)
    cx, cy, rr, _ = find_image_circle(plane)
    h, w = stack.shape
    if not all(math.isfinite(v) for v in (cx, cy, rr)):
        return (w - 1) / 2, (h - 1) / 2, 0.5 * math.hypot(w, h)
    return float(cx), float(cy), float(rr)


def _pooled(dets, refined, target, frame) -> BoardData:
    obj = target.object_points_mm()
    return BoardData(xy_px=np.vstack([r.corners_px for r in refined]),
                     sigma_px=np.hstack([r.sigma_px for r in refined]),
                     obj_mm=np.vstack([obj[d.ids] for d in dets]),
                     view=np.hstack([np.full(len(d.ids), v) for v, d in enumerate(dets)]),
                     n_views=len(dets), frame_px=frame)


def _regrid(images_by_name, dets, refined, target, data, fit):
    """Measure again, at the fitted grid's position, corners far from it (a detector
    corner inside a square, on a sliver at the rim): kept where the new fit lands closer."""
    pred, _ = project_board(fit.intrinsics, fit.poses, data.obj_mm, data.view)
    dist = np.hypot(*(pred - data.xy_px).T)
    out, n_moved = [], 0
    start = 0
    for v, (d, r) in enumerate(zip(dets, refined, strict=True)):
        sl = slice(start, start + len(d.ids))
        start += len(d.ids)
        far = dist[sl] > REGRID_PX
        if not far.any():
            out.append(r)
            continue
        img = np.asarray(images_by_name[d.name], np.float64)
        again = refine_corners(img, pred[sl], d.ids, target.inner_corners,
                               window_share=target.window_share)
        new_d = np.hypot(*(pred[sl] - again.corners_px).T)
        take = far & again.ok & (new_d < dist[sl])
        n_moved += int(take.sum())
        out.append(_merge(r, again, take))
        del v
    return out, n_moved


def _merge(a, b, take):
    from measure.mapping.board.refine import RefinedCorners

    pick = lambda x, y: np.where(take if x.ndim == 1 else take[:, None], y, x)  # noqa: E731
    return RefinedCorners(*(pick(getattr(a, f), getattr(b, f)) for f in
                            ("corners_px", "sigma_px", "ok", "blur_px", "radius_px",
                             "shift_px")))


def _choose_model(data, base: BoardFit, radial_terms, notes):
    """Fits with each number of radial terms; the fewest whose held-out rms is within
    ``MODEL_GAIN`` of the best. Returns (fit, held-out residuals, models summary)."""
    cands = {}
    for n in radial_terms:
        fit = base if n == 0 else fit_intrinsics(data, n_radial=n,
                                                 start=np.r_[base.intrinsics, np.zeros(n)],
                                                 poses=base.poses)
        ho = heldout(data, fit)
        cands[n] = (fit, ho, _rms(ho))
    best = min(c[2] for c in cands.values())
    chosen = min(n for n, c in cands.items() if c[2] <= best * (1 + MODEL_GAIN))
    names = {0: "alpha", 1: "alpha+k1", 2: "alpha+k1+k2"}
    models = {names[n]: {"train_rms_px": c[0].rms_px, "heldout_rms_px": c[2],
                         "intrinsics": dict(zip(intrinsic_names(n), c[0].intrinsics.tolist(),
                                                strict=True))}
              for n, c in cands.items()}
    notes.append(f"radial terms chosen by held-out rms: {names[chosen]} ("
                 + ", ".join(f"{k} {v['heldout_rms_px']:.3f} px" for k, v in models.items())
                 + ")")
    return cands[chosen][0], cands[chosen][1], models, names[chosen]


def _radius_full(theta, samples, n_radial):
    """r(θ)/f for posterior samples of a model with ``n_radial`` terms; shape (n,)."""
    r = np.asarray(radius(theta, 1.0, samples[:, 1]))
    poly = 1.0
    for k in range(n_radial):
        poly = poly + samples[:, 4 + k] * theta ** (2 * (k + 1))
    return r * poly


def _mapping_block(post: BoardPosterior, n_radial, pitch_mm, reach_deg, square_deg):
    s = post.samples
    f_mm = s[:, 0] * pitch_mm
    alpha = s[:, 1]
    sq = math.radians(square_deg)
    h = 1e-5
    deriv = (_radius_full(math.pi / 2 + h, s, n_radial)
             - _radius_full(math.pi / 2 - h, s, n_radial)) / (2 * h)
    comp_sq = ((_radius_full(math.pi / 2, s, n_radial)
                - _radius_full(math.pi / 2 - sq, s, n_radial))
               / (2 * _radius_full(sq / 2, s, n_radial)))
    c_mm = estimate(f_mm / alpha) if np.quantile(alpha, 0.025) > 0 else None
    block = {"focal_length_mm": estimate(f_mm), "alpha": estimate(alpha), "c_mm": c_mm,
             "compression_90": {"square": estimate(comp_sq) if reach_deg >= 90 else None,
                                "derivative": estimate(deriv)},
             "centre_x_px": estimate(s[:, 2]), "centre_y_px": estimate(s[:, 3])}
    for k in range(n_radial):
        block[f"k{k + 1}"] = estimate(s[:, 4 + k])
    return block


def _table(dets, detected_xy, refined, data, fit, ho, post, oc) -> pd.DataFrame:
    flag = post.outlier_probability > OUTLIER_P
    tab = pd.DataFrame({
        "view": [d.name for d in dets for _ in d.ids],
        "corner": np.hstack([d.ids for d in dets]),
        "detected_x_px": detected_xy[:, 0], "detected_y_px": detected_xy[:, 1],
        "x_px": data.xy_px[:, 0], "y_px": data.xy_px[:, 1], "sigma_px": data.sigma_px,
        "refined": np.hstack([r.ok for r in refined]),
        "theta_deg": np.degrees(fit.theta_rad),
        "residual_x_px": fit.residual_px[:, 0], "residual_y_px": fit.residual_px[:, 1],
        "heldout_x_px": ho[:, 0], "heldout_y_px": ho[:, 1],
        "outlier_probability": post.outlier_probability, "outlier": flag})
    if oc.residual_px is not None:
        tab["opencv_residual_x_px"], tab["opencv_residual_y_px"] = oc.residual_px.T
        tab["opencv_heldout_x_px"], tab["opencv_heldout_y_px"] = oc.heldout_residual_px.T
    return tab


def measure_boards(images, target: BoardTarget, *, pixel_pitch_mm: float, circle=None,
                   radial_terms=(0, 1), compare_opencv: bool = True, seed: int = 0,
                   square_deg: float = 2.0, sampler: dict | None = None) -> BoardMapping:
    """Measure the mapping from pictures of a planar board.

    Parameters
    ----------
    images : sequence of (str, ndarray)
        (name, gray picture shape (H, W)) per view, all of one size; not modified.
    target : BoardTarget
    pixel_pitch_mm : float
        Sensor pixel pitch (f in mm = f_px · pitch).
    circle : tuple of float, optional
        Image circle (c_x, c_y, R) px; default: found on the pictures' per-pixel maximum.
    radial_terms : tuple of int
        Candidate numbers of radial terms beyond α; the held-out error chooses.
    compare_opencv : bool
        Run ``cv2.fisheye`` on the same corners.
    seed : int
    square_deg : float
        The protocol's square, for ``compression_90.square``.
    sampler : dict, optional
        Keyword arguments of :func:`~measure.mapping.board.fit.sample_posterior`.

    Raises
    ------
    BoardError
        Fewer than ``MIN_VIEWS`` pictures show the board.
    TargetMismatch
        The board in the pictures has another size than ``[target]`` says.
    """
    images = [(str(n), np.asarray(i)) for n, i in images]
    notes: list[str] = []
    dets, skipped = _detect_all(images, target)
    for name in skipped:
        notes.append(f"board not found in {name}: view skipped")
    by_name = dict(images)
    h, w = dets[0].image_shape
    refined = [refine_corners(np.asarray(by_name[d.name], np.float64), d.corners_px, d.ids,
                              target.inner_corners, window_share=target.window_share)
               for d in dets]
    circ = _circle(images, circle)
    data = _pooled(dets, refined, target, (w, h))
    first = fit_intrinsics(data, n_radial=0, circle=circ)
    refined, n_moved = _regrid(by_name, dets, refined, target, data, first)
    if n_moved:
        notes.append(f"{n_moved} corner(s) far from the fitted grid measured again there")
        data = _pooled(dets, refined, target, (w, h))
        first = fit_intrinsics(data, n_radial=0, start=first.intrinsics, poses=first.poses)
    fit, ho, models, model_name = _choose_model(data, first, radial_terms, notes)
    post = sample_posterior(data, fit, seed=seed, **(sampler or {}))
    if not post.converged:
        notes.append(f"posterior not converged: {post.n_steps} steps, tau {post.tau:.0f}")
    oc = (opencv_fisheye(data, circ, names=[d.name for d in dets]) if compare_opencv else
          OpenCVFisheye("skipped: not asked for", None, None, None, None, None, None))
    flag = post.outlier_probability > OUTLIER_P
    reach = float(np.degrees(fit.theta_rad[~flag].max())) if (~flag).any() else 0.0
    block = _mapping_block(post, fit.n_radial, pixel_pitch_mm, reach, square_deg)
    block["board"] = {
        "views_used": len(dets), "corners_used": int((~flag).sum()),
        "outliers": int(flag.sum()), "reprojection_rms_px": fit.rms_px,
        "heldout_rms_px": _rms(ho), "reach_deg": reach,
        "opencv_fisheye": {"train_rms_px": oc.train_rms_px,
                           "heldout_rms_px": oc.heldout_rms_px, "status": oc.status},
        "model": model_name, "views_skipped": list(skipped), "corners": "board.csv"}
    detected = np.vstack([d.corners_px for d in dets])
    table = _table(dets, detected, refined, data, fit, ho, post, oc)
    return BoardMapping(block=block, table=table, fit=fit, posterior=post, opencv=oc,
                        models=models, views_skipped=tuple(skipped), notes=tuple(notes))
