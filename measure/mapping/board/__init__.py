"""The mapping from planar calibration boards (chessboard, ChArUco): ``[target]`` and
``[[board]]`` sessions (docs/boards.md).

Modules: :mod:`~.detect` (OpenCV's detectors), :mod:`~.refine` (the sub-pixel junction
fit), :mod:`~.fit` (intrinsics, poses, held-out error, emcee posterior),
:mod:`~.opencv_compare` (``cv2.fisheye`` on the same corners), :mod:`~.run`
(:func:`measure_boards`, end to end).
"""

from measure.mapping.board.detect import BoardDetection, BoardTarget, detect_board
from measure.mapping.board.run import (
                                       MIN_VIEWS,
                                       BoardError,
                                       BoardMapping,
                                       TargetMismatch,
                                       measure_boards,
)

__all__ = ["MIN_VIEWS", "BoardDetection", "BoardError", "BoardMapping", "BoardTarget",
           "TargetMismatch", "detect_board", "measure_boards"]
