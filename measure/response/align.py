"""Registration of a bracket's frames: the camera may move between exposures.

A response fit compares each pixel across the frames, so it assumes they see the same
scene point. A real bracket need not: ``../shared/real/brackets/canon-s3-exif`` moves by
1, 9 and 2 px between consecutive frames (tripod creep, a long exposure's shake), and
there every pixel next to an edge compares two different scene points. Left in, that gave
a worst pair log-ratio error of 16 %; registered, 9.4 %.

Method: phase correlation (``cv2.phaseCorrelate``) between frames sorted by time, on an
exposure-independent picture of the scene: the high-pass of ln(code) (black and saturated
areas are flat there, so each frame shows the part of the scene it exposes). First a quick
look at a quarter of the resolution, at consecutive frames and at frames two apart (a
still camera stops there: ~70 ms for 8 frames of 2000×1312); when something moved, the
chain of consecutive shifts at half the resolution, each moved pair measured again at
full resolution. A shift d is believed only when the frames correlate better moved by d
than by −d (see :func:`frame_shifts`). The shifts are chained and rounded to whole pixels,
and every frame is cropped to the common window, so the codes stay the camera's own (an
interpolated code is not the code of the interpolated radiance). A pair that cannot be
compared (a frame with no usable texture) is taken as unshifted, and said so.

Each frame's windowed spectrum is computed once (:func:`_spectrum`) and every pair's
correlation from the two spectra (:func:`_phase_correlation`, ``cv2.phaseCorrelate``'s
method step by step): the quick look compares 13 pairs of 8 frames, and
``cv2.phaseCorrelate`` transformed both frames of each pair again (26 forward transforms
for 8 frames; 0.12 of the 0.19 s CPU the registration of s28's bracket took). A shift too
small to count is not tested against −d (``min_px`` of :func:`_shift`): its answer would
be thrown away.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

_QUICK_SCALE = 4    # motion is looked for at a quarter of the resolution, …
_SCALE = 2          # … measured at half the resolution …
_HP_SIGMA_PX = 8.0   # high-pass scale, frame px
_MIN_RESPONSE = 0.1  # weaker correlation peaks are not trusted
_MIN_GAIN = 0.03     # … nor shifts that do not raise the frames' correlation by this much
_MIN_SHIFT_PX = 1     # frames are cropped only when some frame is off by a whole pixel


def _texture(plane: np.ndarray, zmax: int, scale: int) -> np.ndarray:
    """Exposure-independent high-pass picture of the frame, at 1/scale resolution."""
    import cv2

    H, W = plane.shape
    h2, w2 = max(H // scale, 1), max(W // scale, 1)
    z = np.asarray(plane)
    if z.dtype not in (np.uint8, np.uint16):
        z = z.astype(np.float32)
    if scale > 1:
        z = cv2.resize(z, (w2, h2), interpolation=cv2.INTER_AREA)
    # black and saturated areas are flat, so they carry no high-pass; masking them instead
    # put the mask's own edges into the picture (measured: shifts 3× too large at 1/4)
    if z.dtype in (np.uint8, np.uint16) and zmax < 2 ** 16:
        lz = _log_table(zmax, z.dtype)[z]  # the same values per code, one gather
    else:
        lz = cv2.log(z.astype(np.float32) * (1.0 / max(zmax, 1)) + 1.0 / 256.0)
    hp = lz - cv2.GaussianBlur(lz, (0, 0), _HP_SIGMA_PX / scale)
    # the central part of a size of small prime factors (where phase correlation is fastest)
    hh = next((h for h in range(h2, max(h2 - 64, 0), -1) if cv2.getOptimalDFTSize(h) == h), h2)
    ww = next((w for w in range(w2, max(w2 - 64, 0), -1) if cv2.getOptimalDFTSize(w) == w), w2)
    y0, x0 = (h2 - hh) // 2, (w2 - ww) // 2
    return np.ascontiguousarray(hp[y0:y0 + hh, x0:x0 + ww])


def _log_table(zmax: int, dtype) -> np.ndarray:
    """ln(code / zmax + 1/256) in float32 for every code of ``dtype``, as ``cv2.log`` gives it
    on the frame (the same float32 operations, code by code)."""
    import cv2

    key = (int(zmax), np.dtype(dtype).str)
    table = _LOG_TABLES.get(key)
    if table is None:
        z = np.arange(np.iinfo(dtype).max + 1, dtype=np.float32).reshape(1, -1)
        table = cv2.log(z * (1.0 / max(zmax, 1)) + 1.0 / 256.0).ravel()
        _LOG_TABLES[key] = table
    return table


_LOG_TABLES: dict = {}


def _spectrum(tex: np.ndarray, win: np.ndarray) -> np.ndarray:
    """The windowed texture's spectrum in OpenCV's packed real form (CCS), padded to the
    DFT size ``cv2.phaseCorrelate`` pads to (zeros below and to the right): what that
    function computes of each frame, once a frame here."""
    import cv2

    M, N = cv2.getOptimalDFTSize(tex.shape[0]), cv2.getOptimalDFTSize(tex.shape[1])
    x = tex * win
    if x.shape != (M, N):
        x = cv2.copyMakeBorder(x, 0, M - x.shape[0], 0, N - x.shape[1], cv2.BORDER_CONSTANT,
                               value=0)
    return cv2.dft(x, flags=cv2.DFT_REAL_OUTPUT)


def _unit_ccs(p: np.ndarray) -> np.ndarray:
    """A packed (CCS) cross-power spectrum P normalised as P·|P| / (|P|² + FLT_EPSILON), its
    real entries (DC and Nyquist) as P / (|P| + FLT_EPSILON): OpenCV's magSpectrums and
    divSpectrums in phasecorr.cpp (which form the products in double: here in float32,
    to an ulp of them; the shifts agree to 1e-7 px)."""
    eps = np.float32(np.finfo(np.float32).eps)
    M, N = p.shape
    c = np.empty_like(p)

    def unit(z):  # complex entries
        mag = np.abs(z)
        return z * (mag / (mag * mag + eps))

    j1 = N - 1 if N % 2 == 0 else N     # columns 1 … j1-1 hold (re, im) pairs of every row
    c[:, 1:j1].view(np.complex64)[...] = unit(p[:, 1:j1].view(np.complex64))
    last = M - 1 if M % 2 == 0 else M
    for j in ([0, N - 1] if N % 2 == 0 else [0]):  # the real columns' own packed DFT
        for i in ([0, M - 1] if M % 2 == 0 else [0]):
            c[i, j] = p[i, j] / (abs(p[i, j]) + eps)
        col = p[1:last, j]
        z = unit(col[0::2] + 1j * col[1::2].astype(np.complex64))
        c[1:last:2, j], c[2:last:2, j] = z.real, z.imag
    return c


def _phase_correlation(fa: np.ndarray, fb: np.ndarray) -> tuple[tuple[float, float], float]:
    """((dx, dy), response) of frame b against frame a from their packed spectra
    (:func:`_spectrum`), as ``cv2.phaseCorrelate(a, b, window)`` computes it (Kuglin &
    Hines 1975; OpenCV's phasecorr.cpp): the cross-power spectrum Fa·conj(Fb)
    (``cv2.mulSpectrums``) normalised to unit magnitude (:func:`_unit_ccs`), its inverse
    unscaled and centred (``np.fft.fftshift``: OpenCV 5 centres odd sizes so too), the
    peak, and the weighted centroid of the 5×5 pixels about it (clamped at the borders);
    the response is their sum over the number of pixels."""
    import cv2

    c = _unit_ccs(cv2.mulSpectrums(fa, fb, 0, conjB=True))
    M, N = c.shape
    corr = np.fft.fftshift(cv2.idft(c, flags=cv2.DFT_REAL_OUTPUT))
    py, px = np.unravel_index(int(np.argmax(corr)), corr.shape)
    y0, y1 = max(py - 2, 0), min(py + 2, M - 1)
    x0, x1 = max(px - 2, 0), min(px + 2, N - 1)
    box = corr[y0:y1 + 1, x0:x1 + 1].astype(np.float64)
    total = float(box.sum())
    cx = float(np.sum(box.sum(axis=0) * np.arange(x0, x1 + 1)))
    cy = float(np.sum(box.sum(axis=1) * np.arange(y0, y1 + 1)))
    den = total + float(np.finfo(np.float64).eps)
    return (N / 2.0 - cx / den, M / 2.0 - cy / den), total / (M * N)


def _shift(a: np.ndarray, b: np.ndarray, fa: np.ndarray, fb: np.ndarray, *,
           min_px: float = 0.0) -> tuple[float, float] | None:
    """(dx, dy) of b against a (textures ``a``, ``b``, their spectra ``fa``, ``fb``) when
    the symmetric correlation test passes; None too for a shift shorter than ``min_px``
    (the callers would not count it, so it is not tested)."""
    m = max(4, min(a.shape) // 8)  # the largest shift believed: 1/8 of the frame
    (dx, dy), resp = _phase_correlation(fa, fb)
    if not (math.isfinite(dx) and math.isfinite(dy)) or max(abs(dx), abs(dy)) >= m:
        return None
    if math.hypot(dx, dy) < min_px:
        return None
    if resp >= _MIN_RESPONSE and _ncc(a, b, dx, dy, m) >= _ncc(a, b, -dx, -dy, m) + _MIN_GAIN:
        return dx, dy
    return None


def _ncc(a: np.ndarray, b: np.ndarray, dx: float, dy: float, m: int) -> float:
    """Normalised correlation of a(u) with b(u + d) (b resampled), m px inside the edges."""
    import cv2

    H, W = a.shape
    if dx or dy:
        shift = np.float32([[1, 0, dx], [0, 1, dy]])
        b = cv2.warpAffine(b, shift, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    A = a[m:H - m, m:W - m]
    B = b[m:H - m, m:W - m]
    den = math.sqrt(float(np.sum(A * A)) * float(np.sum(B * B)))
    return float(np.sum(A * B)) / den if den > 0 else 0.0


def _moved(planes: Sequence[np.ndarray], order: Sequence[int], zmax: int) -> bool:
    """A quick look at a quarter of the resolution: did any frame move by a pixel or more
    against the next or the next but one (so that a creep of a pixel a frame shows too)?"""
    import cv2

    tex = [_texture(planes[i], zmax, _QUICK_SCALE) for i in order]
    if min(tex[0].shape) < 32:
        return False
    win = cv2.createHanningWindow(tex[0].shape[::-1], cv2.CV_32F)
    spec = [_spectrum(t, win) if np.any(t) else None for t in tex]
    for gap in (1, 2):
        for k in range(gap, len(tex)):
            if spec[k - gap] is None or spec[k] is None:
                continue
            d = _shift(tex[k - gap], tex[k], spec[k - gap], spec[k],
                       min_px=0.75 / _QUICK_SCALE)
            if d is not None:
                return True
    return False


def frame_shifts(planes: Sequence[np.ndarray], order: Sequence[int], zmax: int
                 ) -> tuple[np.ndarray, list[int]]:
    """Position of every frame's content relative to the first in ``order``, px.

    A pair's shift d is believed only when its phase-correlation peak is clear and the
    frames correlate better moved by d than by −d (by ``_MIN_GAIN``; the same resampling
    either way, so its smoothing favours neither): a real shift correlates far worse at
    −d, a peak of the noise (phase correlation alone reported up to 13 px on the
    renderer's brackets, which do not move) about as well.

    Parameters
    ----------
    planes : sequence of ndarray, shape (H, W)
        One channel's codes, in the order given.
    order : sequence of int
        The frames sorted by exposure time (consecutive frames are compared).
    zmax : int
        Largest code.

    Returns
    -------
    positions : ndarray, shape (P, 2)
        (dx, dy) per frame (order given): frame j's pixel (x + dx, y + dy) shows what the
        first frame's pixel (x, y) shows.
    weak : list of int
        Frames (order given) whose shift from the previous one could not be measured
        (taken as 0).
    """
    import cv2

    P = len(planes)
    pos = np.zeros((P, 2))
    weak: list[int] = []
    if not _moved(planes, order, zmax):
        return pos, weak
    tex = [_texture(planes[i], zmax, _SCALE) for i in order]
    if min(tex[0].shape) < 32:
        return pos, weak
    win = cv2.createHanningWindow(tex[0].shape[::-1], cv2.CV_32F)
    spec = [_spectrum(t, win) for t in tex]
    fine: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    win_f = None
    acc = np.zeros(2)
    for k in range(1, P):
        a, b = tex[k - 1], tex[k]
        if not (np.any(a) and np.any(b)):
            weak.append(int(order[k]))
            pos[order[k]] = acc
            continue
        coarse = _shift(a, b, spec[k - 1], spec[k], min_px=0.75 / _SCALE)
        if coarse is not None:
            # moved: measured again at full resolution (the coarse subpixel estimate is
            # biased by the blur of the reduction: 3.0 px there for 1.1 px here)
            for kk in (k - 1, k):
                if kk not in fine:
                    t_f = _texture(planes[order[kk]], zmax, 1)
                    if win_f is None:
                        win_f = cv2.createHanningWindow(t_f.shape[::-1], cv2.CV_32F)
                    fine[kk] = (t_f, _spectrum(t_f, win_f))
            full = _shift(fine[k - 1][0], fine[k][0], fine[k - 1][1], fine[k][1])
            if full is not None:
                acc = acc + np.array(full)
        pos[order[k]] = acc
    return pos, weak


def align_frames(frames: dict, exposures_s: Sequence[float], *, bits: int,
                 names: Sequence[str] | None = None, reference: str | None = None
                 ) -> tuple[dict, np.ndarray, list[str]]:
    """Frames registered to whole pixels and cropped to their common window.

    Parameters
    ----------
    frames : dict[str, list of ndarray]
        Channel → P code planes (H, W), order given.
    exposures_s : sequence of float
        Shutter times (for the order in which frames are compared).
    bits : int
        Code depth.
    names : sequence of str, optional
        Frame names for the notes.
    reference : str, optional
        Channel the shifts are measured on (default: green, else the first).

    Returns
    -------
    frames : dict
        The same channels, each frame cropped (unchanged when no frame moved by a pixel).
    shifts_px : ndarray of int, shape (P, 2)
        Whole-pixel (dx, dy) of each frame (order given) against the shortest exposure.
    notes : list of str
        What was done or could not be measured.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> base = (rng.random((300, 400)) * 200 + 20).astype(np.uint8)
    >>> moved = np.roll(base, (2, 5), axis=(0, 1))
    >>> fr, sh, notes = align_frames({"green": [base, moved]}, [0.5, 1.0], bits=8)
    >>> sh.tolist(), fr["green"][0].shape
    ([[0, 0], [5, 2]], (298, 395))
    """
    chans = list(frames)
    ref = reference or ("green" if "green" in frames else chans[0])
    planes = list(frames[ref])
    P = len(planes)
    names = list(names) if names is not None else [f"frame {i}" for i in range(P)]
    order = np.argsort(np.asarray(exposures_s, dtype=np.float64), kind="stable")
    pos, weak = frame_shifts(planes, order, 2 ** bits - 1)
    shifts = np.rint(pos).astype(np.int64)
    notes = []
    if weak:
        notes.append("frame registration: the shift of " + ", ".join(names[j] for j in weak)
                     + " from the frame before it could not be measured (too little "
                     "texture usable in both); taken as 0")
    if np.max(np.abs(shifts)) < _MIN_SHIFT_PX:
        return frames, np.zeros_like(shifts), notes
    H, W = planes[0].shape
    x0, y0 = max(0, -int(shifts[:, 0].min())), max(0, -int(shifts[:, 1].min()))
    x1, y1 = W - max(0, int(shifts[:, 0].max())), H - max(0, int(shifts[:, 1].max()))
    if x1 - x0 < W // 2 or y1 - y0 < H // 2:
        notes.append(f"frame registration: the frames moved by up to "
                     f"{int(np.max(np.abs(shifts)))} px, more than half the frame; not "
                     "aligned (a different scene?)")
        return frames, np.zeros_like(shifts), notes
    out = {c: [np.ascontiguousarray(fr[y0 + dy:y1 + dy, x0 + dx:x1 + dx])
               for fr, (dx, dy) in zip(frames[c], shifts, strict=True)] for c in chans}
    worst = int(np.argmax(np.abs(shifts).max(axis=1)))
    notes.append(f"frames moved between exposures (camera not still): up to "
                 f"{int(np.abs(shifts[worst]).max())} px ({names[worst]}); registered to whole "
                 f"pixels and cropped to the common {x1 - x0}×{y1 - y0} px")
    return out, shifts, notes
