"""Rendered planar-board sessions (``measure synth --board``): a chessboard or ChArUco
board at random poses seen through the α model, with the analytic truth.

Each pixel is supersampled s×s; every sample's ray (``measure.model.CameraModel``, which
continues past 90° for lenses wider than 180°) is intersected with the board's plane, the
board's reflectance looked up there (chessboard: the parity of the square; ChArUco: the
pattern OpenCV draws), then the picture is blurred by a Gaussian PSF, given shot-like
noise and written as 8-bit PNG. Rays beyond the field stop are black. The truth of each
view is its pose and the exact pixel of every inner corner.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from measure.model import CameraModel
from measure.results import atomic_write_bytes, atomic_write_json, atomic_write_text
from measure.synth.common import SynthError

__all__ = ["BoardRig", "board_poses", "make_board_session", "render_board_view"]

_BLACK, _WHITE, _SURROUND = 0.06, 0.92, 0.35


@dataclass(frozen=True)
class BoardRig:
    """Lens, camera and board of a rendered board session.

    ``f_px``, ``alpha``: the mapping; ``centre_px``: the optical axis on the sensor;
    ``stop_deg``: the field stop (half-angle); ``size_px``: (width, height);
    ``inner_corners``, ``square_mm``: the board; ``kind``: "chessboard" or "charuco"
    (``dictionary``, ``marker_mm``); ``blur_px``: PSF σ; ``noise``: noise σ at white, as a
    fraction of full scale; ``supersample``: s.
    """

    f_px: float = 150.0
    alpha: float = 0.5
    centre_px: tuple[float, float] = (319.3, 240.6)
    stop_deg: float = 92.0
    size_px: tuple[int, int] = (640, 480)
    inner_corners: tuple[int, int] = (8, 6)
    square_mm: float = 30.0
    kind: str = "chessboard"
    dictionary: str = "DICT_5X5_100"
    marker_mm: float = 22.0
    blur_px: float = 0.7
    noise: float = 0.01
    supersample: int = 4

    @property
    def camera(self) -> CameraModel:
        return CameraModel(self.centre_px[0], self.centre_px[1], 0.0, self.f_px, self.alpha)

    def corners_mm(self) -> np.ndarray:
        nx, ny = self.inner_corners
        j, i = np.divmod(np.arange(nx * ny), nx)
        return np.stack([i * self.square_mm, j * self.square_mm, np.zeros(nx * ny)], axis=1)


def _rotation(rvec) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3, 1))[0]


def _corner_pixels(rig: BoardRig, pose) -> tuple[np.ndarray, np.ndarray]:
    """Truth pixels (N, 2) and field angles (N,) of the inner corners in a pose."""
    xc = rig.corners_mm() @ _rotation(pose[:3]).T + pose[3:]
    theta = np.arctan2(np.hypot(xc[:, 0], xc[:, 1]), xc[:, 2])
    return rig.camera.project(xc / np.linalg.norm(xc, axis=1, keepdims=True)), theta


def _pose_ok(rig: BoardRig, pose, margin_px: float) -> bool:
    xy, theta = _corner_pixels(rig, pose)
    w, h = rig.size_px
    inside = ((xy[:, 0] > margin_px) & (xy[:, 0] < w - 1 - margin_px)
              & (xy[:, 1] > margin_px) & (xy[:, 1] < h - 1 - margin_px))
    normal = _rotation(pose[:3])[:, 2]
    centre = rig.corners_mm().mean(axis=0) @ _rotation(pose[:3]).T + pose[3:]
    facing = float(normal @ centre) > 0.25 * np.linalg.norm(centre)   # front seen, not edge-on
    return bool(inside.all() and np.all(theta < math.radians(rig.stop_deg - 3)) and facing)


def board_poses(rig: BoardRig, n_views: int, *, rng, theta_range_deg=(0.0, 70.0),
                distance_boards=(1.0, 2.2), max_tilt_deg=45.0, tries: int = 4000) -> np.ndarray:
    """Random board poses (rotation vector, t mm), shape (n_views, 6), whose every corner
    lies inside the frame and the field stop, with the board's front toward the camera.

    The board's centre is put at a field angle drawn from ``theta_range_deg`` (uniform in
    cos θ), at a distance of ``distance_boards`` × the board's width, and tilted from
    facing the camera by up to ``max_tilt_deg`` about a random axis.
    """
    nx, ny = rig.inner_corners
    width = (nx + 1) * rig.square_mm
    mid = np.array([(nx - 1) / 2, (ny - 1) / 2, 0.0]) * rig.square_mm
    lo, hi = (math.cos(math.radians(a)) for a in theta_range_deg)
    out = []
    for _ in range(tries):
        th = math.acos(rng.uniform(hi, lo))
        ph = rng.uniform(0, 2 * math.pi)
        d = np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])
        dist = rng.uniform(*distance_boards) * width
        z = d                                # board Z away from the camera: its front seen
        axis = rng.standard_normal(3)
        axis -= axis @ z * z
        axis /= np.linalg.norm(axis)
        tilt = _rotation(axis * math.radians(rng.uniform(0, max_tilt_deg)))
        spin = rng.uniform(0, 2 * math.pi)
        x0 = np.cross([0.0, 1.0, 0.0] if abs(z[1]) < 0.9 else [1.0, 0.0, 0.0], z)
        x0 /= np.linalg.norm(x0)
        x = math.cos(spin) * x0 + math.sin(spin) * np.cross(z, x0)
        rot = tilt @ np.stack([x, np.cross(z, x), z], axis=1)
        import cv2

        pose = np.r_[cv2.Rodrigues(rot)[0].ravel(), dist * d - rot @ mid]
        if _pose_ok(rig, pose, margin_px=4.0):
            out.append(pose)
            if len(out) == n_views:
                return np.array(out)
    raise SynthError(f"could not place {n_views} board views inside the frame and the "
                     f"{rig.stop_deg:g}° stop at {theta_range_deg} deg (found {len(out)})")


def _reflectance(rig: BoardRig, u, v):
    """Board reflectance at board coordinates (mm); the surround beyond its margin."""
    nx, ny = rig.inner_corners
    sq = rig.square_mm
    iu, iv = np.floor(u / sq), np.floor(v / sq)
    on = (iu >= -1) & (iu <= nx - 1) & (iv >= -1) & (iv <= ny - 1)
    margin = (iu >= -2) & (iu <= nx) & (iv >= -2) & (iv <= ny)
    if rig.kind == "chessboard":
        black = ((iu + iv) % 2 == 0) & on
    else:
        black = _charuco_black(rig, u, v) & on
    out = np.where(black, _BLACK, _WHITE)
    return np.where(margin, out, _SURROUND)


@functools.lru_cache(maxsize=4)
def _charuco_texture(inner_corners, square_mm, marker_mm, dictionary, ppm):
    import cv2

    nx, ny = inner_corners
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    board = cv2.aruco.CharucoBoard((nx + 1, ny + 1), square_mm, marker_mm, d)
    return board.generateImage((int((nx + 1) * square_mm * ppm),
                                int((ny + 1) * square_mm * ppm)), marginSize=0)


def _charuco_black(rig: BoardRig, u, v):
    ppm = 12  # texture pixels per mm: markers' cells are resolved far below one image pixel
    tex = _charuco_texture(tuple(rig.inner_corners), float(rig.square_mm),
                           float(rig.marker_mm), rig.dictionary, ppm)
    u, v = np.nan_to_num(u, nan=-1e6), np.nan_to_num(v, nan=-1e6)  # rays that miss the plane
    col = np.clip(((u + rig.square_mm) * ppm).astype(int), 0, tex.shape[1] - 1)
    row = np.clip(((v + rig.square_mm) * ppm).astype(int), 0, tex.shape[0] - 1)
    return tex[row, col] < 128


def render_board_view(rig: BoardRig, pose, *, rng=None) -> np.ndarray:
    """The 8-bit picture (H, W) of the board in ``pose`` (rotation vector, t mm)."""
    from scipy import ndimage

    w, h = rig.size_px
    s = int(rig.supersample)
    off = (np.arange(s) + 0.5) / s - 0.5
    rot = _rotation(pose[:3])
    t = np.asarray(pose[3:], np.float64)
    acc = np.zeros((h, w))
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    for oy in off:
        for ox in off:
            d = rig.camera.directions(xx + ox, yy + oy)          # shape (h, w, 3)
            theta = np.arccos(np.clip(d[..., 2], -1, 1))
            n = rot[:, 2]
            den = d @ n
            with np.errstate(divide="ignore", invalid="ignore"):
                lam = (t @ n) / den
            p = lam[..., None] * d - t
            u, v = p @ rot[:, 0], p @ rot[:, 1]
            val = np.where(np.isfinite(lam) & (lam > 0), _reflectance(rig, u, v), _SURROUND)
            inside = np.isfinite(theta) & (theta <= math.radians(rig.stop_deg))
            acc += np.where(inside, val, 0.0)
    img = ndimage.gaussian_filter(acc / (s * s), rig.blur_px) if rig.blur_px > 0 else acc / s**2
    if rng is not None and rig.noise > 0:
        img = img + rng.standard_normal(img.shape) * rig.noise * np.sqrt(np.clip(img, 0, 1))
    return np.clip(np.rint(img * 255), 0, 255).astype(np.uint8)


def make_board_session(out, rig: BoardRig, *, n_views: int = 10, seed: int = 0,
                       pixel_pitch_mm: float = 0.005, beyond_90: bool = False,
                       name: str | None = None) -> Path:
    """Write a ``[target]`` + ``[[board]]`` session folder and its ``truth.json``.

    ``beyond_90``: half the views are placed near the rim (board centre at 75–88°), so
    that their corners reach past 90° when the stop allows (a lens wider than 180°).
    """
    import cv2

    out = Path(out)
    rng = np.random.default_rng(seed)
    if beyond_90:
        near = board_poses(rig, n_views // 2, rng=rng, theta_range_deg=(75.0, 88.0),
                           distance_boards=(1.0, 1.6), max_tilt_deg=30.0)
        rest = board_poses(rig, n_views - n_views // 2, rng=rng, theta_range_deg=(0.0, 60.0))
        poses = np.vstack([near, rest])
    else:
        poses = board_poses(rig, n_views, rng=rng)
    views = []
    lines = _manifest_head(rig, name or out.name, pixel_pitch_mm)
    for k, pose in enumerate(poses):
        img = render_board_view(rig, pose, rng=rng)
        rel = f"board/view{k + 1:02d}.png"
        ok, buf = cv2.imencode(".png", img)
        if not ok:
            raise SynthError(f"{rel}: PNG encoding failed")
        atomic_write_bytes(out / rel, buf.tobytes())
        xy, theta = _corner_pixels(rig, pose)
        views.append({"file": rel, "rvec": pose[:3].tolist(), "t_mm": pose[3:].tolist(),
                      "corners_px": xy.tolist(), "max_theta_deg": float(np.degrees(theta.max()))})
        lines += ["[[board]]", f'file = "{rel}"', ""]
    atomic_write_text(out / "session.toml", "\n".join(lines))
    truth = {"f_px": rig.f_px, "f_mm": rig.f_px * pixel_pitch_mm, "alpha": rig.alpha,
             "centre_px": list(rig.centre_px), "stop_deg": rig.stop_deg,
             "pixel_pitch_mm": pixel_pitch_mm, "inner_corners": list(rig.inner_corners),
             "square_mm": rig.square_mm, "kind": rig.kind, "views": views,
             "reach_deg": max(v["max_theta_deg"] for v in views)}
    atomic_write_json(out / "truth.json", truth)
    return out


def _manifest_head(rig: BoardRig, name: str, pitch: float) -> list[str]:
    lines = ["schema = 1", f"name = {json.dumps(name)}", 'protocol = "kumler-bauer-2000"', "",
             "[camera]", 'model = "rendered board camera"', f"pixel_pitch_mm = {pitch!r}", "",
             "[lens]", f'model = "rendered alpha {rig.alpha:g}, {2 * rig.stop_deg:g} deg"',
             "f_number = 5.6", "", "[target]", f'kind = "{rig.kind}"',
             f"inner_corners = [{rig.inner_corners[0]}, {rig.inner_corners[1]}]",
             f"square_mm = {rig.square_mm!r}"]
    if rig.kind == "charuco":
        lines += [f'dictionary = "{rig.dictionary}"', f"marker_mm = {rig.marker_mm!r}"]
    return [*lines, ""]
