"""The board branch of the mapping stage: a session's ``[target]`` and ``[[board]]``
pictures through :func:`~measure.mapping.board.run.measure_boards` (called by
``measure.pipeline``)."""

from __future__ import annotations

import numpy as np

from measure.errors import ImageError
from measure.mapping.board.detect import BoardTarget
from measure.mapping.board.run import BoardMapping, measure_boards
from measure.model import CameraModel

__all__ = ["board_camera", "measure_session_boards"]


def board_camera(bm: BoardMapping) -> CameraModel:
    """The camera of the posterior median: centre, f_px and α (no roll: poses hold it).

    With radial terms the α model is only the leading part of the mapping; the other
    stages get that part (their field angles are then approximate by the k terms' share).
    """
    med = np.median(bm.posterior.samples, axis=0)
    return CameraModel(float(med[2]), float(med[3]), 0.0, float(med[0]), float(med[1]))


def measure_session_boards(session, images, *, seed: int = 0) -> BoardMapping:
    """Measure the mapping of a session's board pictures.

    Parameters
    ----------
    session : measure.session.Session
        With ``target`` and ``board``.
    images : measure.store.ImageStore
        Decodes the pictures (the green plane; codes are enough: no response is needed).
    seed : int

    Raises
    ------
    ImageError
        A picture whose green plane is not on the full pixel grid (a raw file's 2×2 plane).
    """
    t = session.target
    target = BoardTarget(kind=t.kind, inner_corners=tuple(t.inner_corners),
                         square_mm=float(t.square_mm), dictionary=t.dictionary,
                         marker_mm=t.marker_mm)
    decoded = images.load(list(session.board), ("green",), label="board")
    views = []
    for shot, img in zip(session.board, decoded, strict=True):
        plane = img.planes["green"]
        if getattr(plane, "step_px", 1.0) != 1.0:
            raise ImageError(f"{shot.file}: board pictures need a full-resolution plane "
                             f"(this one has a {plane.step_px:g} px step; give a JPEG, PNG or "
                             "TIFF)")
        views.append((shot.file, np.asarray(plane.data, np.float64)))
    bm = measure_boards(views, target, pixel_pitch_mm=session.pixel_pitch_mm, seed=seed)
    cam = board_camera(bm)
    bm.block["cameras"] = [{"image": shot.file, "centre_x_px": cam.centre_x_px,
                            "centre_y_px": cam.centre_y_px, "roll_deg": 0.0}
                           for shot in session.board
                           if shot.file not in bm.views_skipped]
    return bm
