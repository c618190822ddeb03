"""The comparison: OpenCV's fisheye calibration (Kannala–Brandt, ``cv2.fisheye``) on the
same corners, with the same leave-one-view-out.

``cv2.fisheye.calibrate`` diverges (10–240 px) or raises from its own start on real
fisheye sets (../shared/research/planar-board-anchor.md), so it is started from the image
circle: c at the circle's centre, f = R/θ_rim (θ_rim = 90°, then 100° and 80° if that
fails), k = 0, with ``CALIB_USE_INTRINSIC_GUESS | CALIB_RECOMPUTE_EXTRINSIC |
CALIB_FIX_SKEW``. Its model cannot put a ray beyond 90° where it belongs
(``projectPoints`` sends it to the opposite side), so such sets usually fail; ``status``
then says why. A held-out view's pose is fitted with the fold's intrinsics held, by the
same robust least squares as ours, through the Kannala–Brandt formula in its atan2 form
(identical to OpenCV's below 90°).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from measure.mapping.board.fit import BoardData, pose_from_rays, rotation_matrices

__all__ = ["DIVERGED_RMS_PX", "OpenCVFisheye", "kb_project", "ocam_project", "ocamcalib_residuals",
           "opencv_fisheye", "read_ocamcalib"]

DIVERGED_RMS_PX = 5.0        # a train rms above this is reported as a divergence
_RIM_DEG = (90.0, 100.0, 80.0)


@dataclass(frozen=True)
class OpenCVFisheye:
    """OpenCV fisheye on the board corners.

    Attributes
    ----------
    status : str
        ``"ok"``, or why it failed (the cv2 error, a divergence, failed folds).
    train_rms_px, heldout_rms_px : float or None
        rms over all corners (held-out: over the folds that ran).
    camera_matrix : ndarray, shape (3, 3) or None
    distortion : ndarray, shape (4,) or None
        k₁ … k₄.
    residual_px, heldout_residual_px : ndarray, shape (N, 2) or None
        Predicted minus measured (NaN for the corners of failed folds).
    """

    status: str
    train_rms_px: float | None
    heldout_rms_px: float | None
    camera_matrix: np.ndarray | None
    distortion: np.ndarray | None
    residual_px: np.ndarray | None
    heldout_residual_px: np.ndarray | None


def kb_project(camera_matrix, distortion, poses, obj_mm, view) -> np.ndarray:
    """Kannala–Brandt pixels (atan2 form, no skew) of board points; shape (N, 2)."""
    k = np.asarray(camera_matrix, np.float64)
    d = np.asarray(distortion, np.float64).ravel()
    rot = rotation_matrices(np.asarray(poses)[:, :3])[view]
    xc = np.einsum("nij,nj->ni", rot, obj_mm) + np.asarray(poses)[view, 3:]
    rho = np.hypot(xc[:, 0], xc[:, 1])
    th = np.arctan2(rho, xc[:, 2])
    t2 = th * th
    thd = th * (1 + t2 * (d[0] + t2 * (d[1] + t2 * (d[2] + t2 * d[3]))))
    s = thd / np.where(rho > 0, rho, np.inf)
    return np.stack([k[0, 0] * s * xc[:, 0] + k[0, 2], k[1, 1] * s * xc[:, 1] + k[1, 2]], axis=1)


def _calibrate(data: BoardData, circle, rim_deg):
    """(K, D, poses (V, 6), rms) from cv2.fisheye.calibrate; raises cv2.error."""
    import cv2

    cx, cy, rr = circle
    f0 = rr / math.radians(rim_deg)
    k = np.array([[f0, 0, cx], [0, f0, cy], [0, 0, 1]], np.float64)
    dist = np.zeros((4, 1))
    obj = [data.obj_mm[data.view == v][None].astype(np.float64) for v in range(data.n_views)]
    img = [data.xy_px[data.view == v][None].astype(np.float64) for v in range(data.n_views)]
    flags = (cv2.fisheye.CALIB_USE_INTRINSIC_GUESS | cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC
             | cv2.fisheye.CALIB_FIX_SKEW)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-10)
    rms, k, dist, rv, tv = cv2.fisheye.calibrate(obj, img, data.frame_px, k, dist,
                                                  flags=flags, criteria=crit)
    poses = np.hstack([np.asarray(rv).reshape(-1, 3), np.asarray(tv).reshape(-1, 3)])
    return k, dist.ravel(), poses, float(rms)


def _calibrate_from_circle(data, circle):
    """Try the rim angles in turn; returns (K, D, poses, rms, note) or raises the last error."""
    import cv2

    last = "no start tried"
    for rim in _RIM_DEG:
        try:
            k, d, poses, _ = _calibrate(data, circle, rim)
        except cv2.error as exc:
            last = _cv2_reason(exc)
            continue
        res = kb_project(k, d, poses, data.obj_mm, data.view) - data.xy_px
        rms = float(np.sqrt(np.mean(np.sum(res ** 2, axis=1))))
        if np.isfinite(rms) and rms < DIVERGED_RMS_PX:
            return k, d, poses, res, rms
        last = f"diverged (train rms {rms:.3g} px from f = R/{rim:g}°)"
    raise RuntimeError(last)


def _cv2_reason(exc) -> str:
    """The part of a cv2.error that says what went wrong, on one line."""
    text = " ".join(str(exc).split())
    i = text.find("error: (")
    text = text[i + len("error: "):] if i >= 0 else text
    return "cv2.error " + text[:200]


def _heldout_pose(k, d, xy, obj):
    """Pose of one view with K, D held: rays by cv2.fisheye.undistortPoints, then LM."""
    import cv2
    from scipy.optimize import least_squares

    und = cv2.fisheye.undistortPoints(xy[None].astype(np.float64), k, d.reshape(4, 1))
    rays = np.c_[und.reshape(-1, 2), np.ones(len(xy))]
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    p0 = pose_from_rays(rays, obj)
    view = np.zeros(len(xy), int)

    def resid(p):
        return (kb_project(k, d, p[None], obj, view) - xy).ravel()

    p = least_squares(resid, p0, loss="soft_l1", f_scale=1.0, method="trf").x
    return kb_project(k, d, p[None], obj, view) - xy


def opencv_fisheye(data: BoardData, circle, *, names=None) -> OpenCVFisheye:
    """OpenCV fisheye on ``data``, all views and leave-one-view-out.

    Parameters
    ----------
    data : BoardData
    circle : tuple of float
        Image circle (c_x, c_y, R), px: the start.
    names : sequence of str, optional
        View names for the status line.

    Returns
    -------
    OpenCVFisheye
        Never raises for a failing calibration: ``status`` says what went wrong.
    """
    names = list(names) if names is not None else [f"view {v}" for v in range(data.n_views)]
    try:
        k, d, _, res, rms = _calibrate_from_circle(data, circle)
    except RuntimeError as exc:
        return OpenCVFisheye(f"failed: {exc}", None, None, None, None, None, None)
    held = np.full_like(data.xy_px, np.nan)
    failed = []
    for v in range(data.n_views):
        others = [u for u in range(data.n_views) if u != v]
        try:
            kf, df, _, _, _ = _calibrate_from_circle(data.subset(others), circle)
        except RuntimeError as exc:
            failed.append(f"{names[v]} ({str(exc)[:80]})")
            continue
        m = data.view == v
        held[m] = _heldout_pose(kf, df, data.xy_px[m], data.obj_mm[m])
    ok = np.all(np.isfinite(held), axis=1)
    h_rms = float(np.sqrt(np.mean(np.sum(held[ok] ** 2, axis=1)))) if ok.any() else None
    status = "ok" if not failed else (f"held-out folds failed for {len(failed)} of "
                                      f"{data.n_views} views: " + "; ".join(failed[:3]))
    return OpenCVFisheye(status, rms, h_rms, k, d, res, held)


def read_ocamcalib(path) -> dict:
    """An OCamCalib ``calib_results.txt``: pol, invpol, centre (row, column; 0-based),
    affine c, d, e and the image size (height, width)."""
    rows = []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            rows.append([float(v) for v in line.split()])
    if len(rows) < 5:
        raise ValueError(f"{path}: not an OCamCalib calib_results.txt (5 value lines needed)")
    pol, inv = rows[0][1:1 + int(rows[0][0])], rows[1][1:1 + int(rows[1][0])]
    return {"pol": np.array(pol), "invpol": np.array(inv), "centre_row_col": tuple(rows[2][:2]),
            "cde": tuple(rows[3][:3]), "size_hw": tuple(int(v) for v in rows[4][:2])}


def ocam_project(model: dict, xc) -> np.ndarray:
    """Pixels (x = column, y = row), shape (N, 2), of camera-frame points (x right, y down,
    z forward), through OCamCalib's ``world2cam`` (its frame: x along rows, z backward)."""
    xc = np.asarray(xc, np.float64)
    p = np.stack([xc[:, 1], xc[:, 0], -xc[:, 2]], axis=1)
    norm = np.hypot(p[:, 0], p[:, 1])
    theta = np.arctan(p[:, 2] / np.where(norm > 0, norm, 1e-300))
    rho = np.polyval(model["invpol"][::-1], theta)
    x, y = p[:, 0] / norm * rho, p[:, 1] / norm * rho
    c, d, e = model["cde"]
    row0, col0 = model["centre_row_col"]
    return np.stack([x * e + y + col0, x * c + y * d + row0], axis=1)


def ocamcalib_residuals(model: dict, data: BoardData, poses0) -> np.ndarray:
    """Residuals (N, 2) of a fixed OCamCalib calibration, each view's pose fitted (soft-L1
    least squares from ``poses0``): its intrinsics were not fitted to these corners, so
    this is comparable to a held-out rms."""
    from scipy.optimize import least_squares

    out = np.full_like(data.xy_px, np.nan)
    for v in range(data.n_views):
        m = data.view == v
        obj, xy = data.obj_mm[m], data.xy_px[m]

        def resid(p, obj=obj, xy=xy):
            xc = obj @ rotation_matrices(p[:3]).T + p[3:]
            return (ocam_project(model, xc) - xy).ravel()

        p = least_squares(resid, np.asarray(poses0[v], np.float64), loss="soft_l1",
                          f_scale=1.0).x
        out[m] = resid(p).reshape(-1, 2)
    return out
