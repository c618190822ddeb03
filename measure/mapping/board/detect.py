"""Finding a planar calibration board (chessboard or ChArUco) in a fisheye picture.

The detectors are OpenCV's: for a chessboard ``cv2.findChessboardCorners`` (adaptive
threshold, fast, copes with the strong curvature of a fisheye picture) and, where it
fails, ``cv2.findChessboardCornersSB`` (exhaustive, with and without normalisation);
for a ChArUco board ``cv2.aruco.CharucoDetector`` (a partial board is enough). Their
corners are only a start: :mod:`measure.mapping.board.refine` measures each corner
again with sub-pixel care.

Pixel (0, 0) is the centre of the top-left pixel; points are (x, y).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from measure.errors import ManifestError

__all__ = ["BOARD_KINDS", "BoardDetection", "BoardTarget", "detect_board", "probe_board_size"]

BOARD_KINDS = ("chessboard", "charuco")
MIN_CHARUCO_CORNERS = 8


@dataclass(frozen=True)
class BoardTarget:
    """The board of a session's ``[target]`` table.

    Attributes
    ----------
    kind : str
        ``"chessboard"`` or ``"charuco"``.
    inner_corners : tuple of int
        (columns, rows) of inner corners, where four squares meet.
    square_mm : float
        Side of one square, mm.
    dictionary : str or None
        ChArUco only: the ArUco dictionary name, e.g. ``"DICT_5X5_100"``.
    marker_mm : float or None
        ChArUco only: side of one marker, mm.
    """

    kind: str
    inner_corners: tuple[int, int]
    square_mm: float
    dictionary: str | None = None
    marker_mm: float | None = None

    def __post_init__(self):
        if self.kind not in BOARD_KINDS:
            raise ManifestError(f"target.kind must be one of {', '.join(BOARD_KINDS)} "
                                f"(got {self.kind!r})")
        nx, ny = self.inner_corners
        if min(nx, ny) < 2:
            raise ManifestError(f"target.inner_corners must be two integers >= 2 "
                                f"(got {list(self.inner_corners)})")
        if not self.square_mm > 0:
            raise ManifestError(f"target.square_mm must be > 0 (got {self.square_mm!r})")
        if self.kind == "charuco":
            import cv2

            if self.dictionary is None or not hasattr(cv2.aruco, str(self.dictionary)):
                raise ManifestError(f"target.dictionary: unknown ArUco dictionary "
                                    f"{self.dictionary!r} (e.g. \"DICT_5X5_100\")")
            if self.marker_mm is None or not 0 < self.marker_mm < self.square_mm:
                raise ManifestError(f"target.marker_mm must be > 0 and < square_mm "
                                    f"{self.square_mm:g} (got {self.marker_mm!r})")

    @property
    def window_share(self) -> float:
        """Share of the grid spacing the corner refinement may look at: a ChArUco board's
        markers sit (square − marker)/2 inside its white squares."""
        from measure.mapping.board.refine import WINDOW_SHARE

        if self.kind != "charuco":
            return WINDOW_SHARE
        return min(WINDOW_SHARE, 0.9 * (self.square_mm - self.marker_mm) / (2 * self.square_mm))

    @property
    def n_corners(self) -> int:
        return int(self.inner_corners[0] * self.inner_corners[1])

    def object_points_mm(self) -> np.ndarray:
        """Board coordinates (X, Y, 0) of every inner corner, mm, row by row; shape (N, 3)."""
        nx, ny = self.inner_corners
        j, i = np.divmod(np.arange(nx * ny), nx)
        return np.stack([i * self.square_mm, j * self.square_mm, np.zeros(nx * ny)], axis=1)

    def charuco_board(self):
        """The ``cv2.aruco.CharucoBoard`` of a ChArUco target."""
        import cv2

        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        nx, ny = self.inner_corners
        return cv2.aruco.CharucoBoard((nx + 1, ny + 1), float(self.square_mm),
                                      float(self.marker_mm), d)


@dataclass(frozen=True)
class BoardDetection:
    """Corners of one board picture as the detector found them.

    Attributes
    ----------
    name : str
        The picture (its file name relative to the session).
    corners_px : ndarray, shape (N, 2)
        Detected corner positions (x, y), px.
    ids : ndarray of int, shape (N,)
        Index of each corner into :meth:`BoardTarget.object_points_mm`.
    method : str
        Which detector found it.
    image_shape : tuple of int
        (rows, columns) of the picture.
    """

    name: str
    corners_px: np.ndarray
    ids: np.ndarray
    method: str
    image_shape: tuple[int, int]


def _gray8(image) -> np.ndarray:
    """An 8-bit single-channel copy of ``image`` (float images in [0, 1] or any range)."""
    a = np.asarray(image)
    if a.ndim == 3:
        a = a.mean(axis=2)
    if a.dtype == np.uint8:
        return np.ascontiguousarray(a)
    a = a.astype(np.float64)
    lo, hi = np.nanpercentile(a, [0.5, 99.5])
    scale = 255.0 / (hi - lo) if hi > lo else 1.0
    return np.clip((a - lo) * scale, 0, 255).astype(np.uint8)


def _chessboard(g: np.ndarray, size: tuple[int, int]):
    """(corners (N, 2), method) or None: classic detector first, then the SB detector."""
    import cv2

    classic = cv2.CALIB_CB_ADAPTIVE_THRESH
    for flags, label in ((classic | cv2.CALIB_CB_NORMALIZE_IMAGE, "classic"),
                         (classic, "classic (no normalisation)")):
        ok, c = cv2.findChessboardCorners(g, size, flags=flags)
        if ok:
            return c.reshape(-1, 2).astype(np.float64), label
    sb = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
    for flags, label in ((sb, "SB"), (sb | cv2.CALIB_CB_NORMALIZE_IMAGE, "SB (normalised)")):
        ok, c = cv2.findChessboardCornersSB(g, size, flags=flags)
        if ok:
            return c.reshape(-1, 2).astype(np.float64), label
    return None


def _charuco(g: np.ndarray, target: BoardTarget):
    import cv2

    det = cv2.aruco.CharucoDetector(target.charuco_board())
    corners, ids, _, _ = det.detectBoard(g)
    if corners is None or ids is None or len(ids) < MIN_CHARUCO_CORNERS:
        return None
    return (np.asarray(corners, np.float64).reshape(-1, 2),
            np.asarray(ids, np.int64).reshape(-1))


def detect_board(image, target: BoardTarget, *, name: str = "view") -> BoardDetection | None:
    """Find the board of ``target`` in one picture.

    Parameters
    ----------
    image : ndarray, shape (H, W) or (H, W, 3)
        The picture (8-bit, or float of any range); not modified.
    target : BoardTarget
        The board.
    name : str
        The picture's name, carried into the result.

    Returns
    -------
    BoardDetection or None
        None where the board is not found (a chessboard must be seen whole; a ChArUco
        board needs at least 8 of its corners).
    """
    g = _gray8(image)
    if target.kind == "chessboard":
        found = _chessboard(g, tuple(int(v) for v in target.inner_corners))
        if found is None:
            return None
        corners, method = found
        ids = np.arange(target.n_corners)
    else:
        found = _charuco(g, target)
        if found is None:
            return None
        corners, ids = found
        method = "charuco"
    return BoardDetection(name=name, corners_px=corners, ids=ids, method=method,
                          image_shape=tuple(int(v) for v in g.shape[:2]))


def probe_board_size(image, target: BoardTarget, *, max_extra: int = 3) -> tuple[int, int] | None:
    """The inner-corner count of a chessboard that *is* in the picture, if not the target's.

    Tries the sizes within ``max_extra`` corners of the target's in each direction with the
    fast classic detector; returns the largest size found, or None. Used to say that a
    ``[target]`` contradicts the board in the pictures.
    """
    import cv2

    if target.kind != "chessboard":
        return None
    g = _gray8(image)
    nx, ny = target.inner_corners
    sizes = sorted({(a, b) for a in range(max(3, nx - max_extra), nx + max_extra + 1)
                    for b in range(max(3, ny - max_extra), ny + max_extra + 1)}
                   - {(nx, ny), (ny, nx)}, key=lambda s: -s[0] * s[1])
    adaptive = cv2.CALIB_CB_ADAPTIVE_THRESH
    found = None
    for s in sizes:
        for flags in (adaptive | cv2.CALIB_CB_NORMALIZE_IMAGE, adaptive):
            if cv2.findChessboardCorners(g, s, flags=flags)[0]:
                found = s
                break
        if found:
            break
    if found is None:
        return None
    # the classic detector may find part of a board: the SB detector tries the larger
    # sizes next to it (largest first)
    bigger = sorted({(found[0] + a, found[1] + b) for a in range(3) for b in range(3)}
                    - {found, (nx, ny), (ny, nx)}, key=lambda s: -s[0] * s[1])
    sb = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
    for s in bigger:
        if cv2.findChessboardCornersSB(g, s, flags=sb)[0]:
            return s
    return found
