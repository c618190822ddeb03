"""What the report draws, as plain arrays and tables: :class:`ReportInputs`, and
:func:`inputs_from_run`, which reads them from one run's stage results.

Nothing here imports matplotlib, pandas or a stage: the pipeline builds these inputs in
its own process and the figures are drawn elsewhere (:mod:`measure.report.pool`).
"""

from __future__ import annotations

import datetime as _dt
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from measure.errors import MeasureError
from measure.table import Columns

__all__ = [
    "BoardInputs",
    "FileRecord",
    "IlluminationInputs",
    "MappingInputs",
    "PointsInputs",
    "ReportImage",
    "ReportInputs",
    "ResponseInputs",
    "SessionInfo",
    "board_inputs",
    "collect_versions",
    "inputs_from_run",
    "thumbnail",
]


# --------------------------------------------------------------------------- inputs
@dataclass(frozen=True)
class ReportImage:
    """A small picture for the report and where its pixels sit on the sensor.

    Thumbnail pixel (i, j) (row, col) sits at sensor point (x0 + step·j, y0 + step·i),
    the convention of ``Plane`` (docs/conventions.md).

    Attributes
    ----------
    data : ndarray
        uint8 (or float in [0, 1]) gray (H, W) or RGB (H, W, 3).
    x0_px, y0_px : float
        Sensor position of thumbnail pixel (0, 0), sensor pixels.
    step_px : float
        Sensor pixels per thumbnail pixel (e.g. 8.0 for a 1/8 thumbnail).
    caption : str
        What the picture is (the file name, say).
    """

    data: np.ndarray
    x0_px: float = 0.0
    y0_px: float = 0.0
    step_px: float = 1.0
    caption: str = ""

    def extent(self) -> tuple[float, float, float, float]:
        """(left, right, bottom, top) in sensor pixels for ``imshow`` (y down)."""
        h, w = self.data.shape[:2]
        s = self.step_px
        return (self.x0_px - s / 2, self.x0_px + s * (w - 0.5),
                self.y0_px + s * (h - 0.5), self.y0_px - s / 2)


@dataclass(frozen=True)
class FileRecord:
    """One input image of the session, as the report lists it."""

    file: str
    sha256: str = ""
    kind: str = ""                    # "bracket" | "mapping" | "illumination" | "points"
    exposure_s: float | None = None
    exposure_source: str | None = None  # "manifest" | "exif" | "none"
    rotation_deg: float | None = None


@dataclass(frozen=True)
class SessionInfo:
    """What was measured and how (all optional; ``results["session"]`` fills gaps)."""

    name: str | None = None
    lens: str | None = None
    camera: str | None = None
    camera_kind: str | None = None
    f_number: float | None = None
    pixel_pitch_mm: float | None = None
    protocol_name: str | None = None
    protocol_source: str | None = None
    folder: str | None = None
    files: Sequence[FileRecord | tuple] = ()


@dataclass(frozen=True)
class ResponseInputs:
    """The camera response for its figure.

    codes shape (N,); curves channel → (N,) relative exposure (NaN where unusable);
    residual_codes, residuals shape (M,): samples of the fit's residuals against code.
    """

    codes: np.ndarray
    curves: Mapping[str, np.ndarray]
    residual_codes: np.ndarray | None = None
    residuals: np.ndarray | None = None
    residual_label: str = "residual (log₂ exposure)"
    method: str | None = None
    residual_rms: np.ndarray | None = None   # (M,) with residual_codes: a binned profile
    notes: Sequence[str] = ()


@dataclass(frozen=True)
class MappingInputs:
    """The mapping posterior and its data for the figures.

    Attributes
    ----------
    edges : measure.table.Columns
        edges.csv (k, azimuth_deg, theta_deg, r_px, sigma_px, residual_px, used, image,
        channel, s_px, x_px, y_px).
    samples : ndarray, shape (n, p)
        Posterior samples; ``param_names`` (p,) names them (f as "f_mm" or "f_px",
        "alpha", ...).
    chain : ndarray, shape (n_steps, n_walkers, p), optional
        The whole chain, for the traces; without it the samples are drawn in order.
    tau : float or ndarray (p,)
        Integrated autocorrelation time(s), steps.
    f_mm, alpha : float
        Posterior medians (taken from results["mapping"] where absent).
    image : ReportImage, optional
        A thumbnail of one mapping image (its sensor scale inside); ``image_name`` says
        which (edges of that image are drawn); ``rim_zoom`` a full-resolution crop.
    lateral_color : mapping channel → (theta_deg (K,), delta_um (K,), sigma_um or None)
        Radius of the channel minus green's, micrometres, for the figure.
    truths : mapping name → value, optional
        Known true values (synthetic sessions), drawn on the corner plot.
    """

    edges: Any = None
    samples: np.ndarray | None = None
    param_names: Sequence[str] = ()
    chain: np.ndarray | None = None
    tau: Any = None
    n_steps: int | None = None
    burn_in: int | None = None
    converged: bool | None = None
    pixel_pitch_mm: float | None = None
    f_mm: float | None = None
    alpha: float | None = None
    image: ReportImage | None = None
    image_name: str | None = None
    rim_zoom: ReportImage | None = None
    centre_xy_px: tuple[float, float] | None = None
    lateral_color: Mapping[str, tuple] | None = None
    truths: Mapping[str, float] | None = None
    zoom_half_px: float | None = None
    notes: Sequence[str] = ()


@dataclass(frozen=True)
class IlluminationInputs:
    """Relative illumination for its figures.

    table: illumination.csv (theta_deg, value, ci68_lo, ci68_hi, ci95_lo, ci95_hi, left,
    right; values relative, 1 on the axis); wall shape (H, W) with wall_extent_deg
    (left, right, bottom, top); gains: image → relative exposure gain (flicker).
    """

    table: Any = None
    wall: np.ndarray | None = None
    wall_extent_deg: tuple[float, float, float, float] | None = None
    wall_labels: tuple[str, str] = ("wall azimuth ψ (°)", "elevation (°)")
    gains: Mapping[str, float] | None = None
    angles_deg: Sequence[float] = ()
    notes: Sequence[str] = ()


@dataclass(frozen=True)
class PointsInputs:
    """Points at known angles (stars): table with theta_deg, residual_px (used, name,
    x_px, y_px), and an image thumbnail."""

    table: Any = None
    image: ReportImage | None = None
    notes: Sequence[str] = ()


@dataclass(frozen=True)
class BoardInputs:
    """A planar-board mapping's corners for its figures.

    Attributes
    ----------
    table : DataFrame
        board.csv: one row per corner (``view``, ``x_px``, ``y_px``, ``residual_x_px``,
        ``residual_y_px``, ``heldout_x_px``, ``heldout_y_px``, ``outlier``, and OpenCV's
        ``opencv_heldout_x_px``, ``opencv_heldout_y_px`` where it ran); residuals are
        model − measured, px.
    centre_xy_px : (float, float)
        The fitted image centre (posterior median), px.
    model : str
        Our model chosen by held-out error ("alpha", "alpha+k1", …).
    notes : sequence of str
        The board stage's remarks (views skipped, corners measured again, …).
    """

    table: Any = None
    centre_xy_px: tuple[float, float] | None = None
    model: str = "alpha"
    notes: Sequence[str] = ()


@dataclass(frozen=True)
class ReportInputs:
    """Everything the report draws besides results.json; every field optional.

    versions: package → version (see :func:`collect_versions`); date: ISO text;
    warnings: lines to show; stages: stage → status (defaults to results["stages"]).
    """

    session: SessionInfo | None = None
    versions: Mapping[str, str] | None = None
    date: str | None = None
    response: ResponseInputs | None = None
    mapping: MappingInputs | None = None
    illumination: IlluminationInputs | None = None
    points: PointsInputs | None = None
    board: BoardInputs | None = None
    warnings: Sequence[str] = ()
    stages: Mapping[str, str] | None = None
    title: str | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)


def collect_versions(packages: Sequence[str] = ("measure", "numpy", "scipy",
                                                 "opencv-contrib-python-headless", "rawpy",
                                                 "emcee", "contourpy", "pandas")
                     ) -> dict[str, str]:
    """Installed versions of ``packages`` ("not installed" where absent)."""
    from importlib import metadata

    out = {}
    for p in packages:
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            out[p] = "not installed"
    return out


# --------------------------------------------------------------------------- from a run
def _display_uint8(data, *, code_max: float | None = None) -> np.ndarray:
    """A plane's data as 8-bit gray for display: codes scaled, linear data gamma-encoded."""
    d = np.asarray(data, dtype=np.float64)
    if np.issubdtype(np.asarray(data).dtype, np.floating):  # linear (raw): encode for the eye
        top = np.nanpercentile(d, 99.5) or 1.0
        d = np.clip(d / top, 0, 1) ** (1 / 2.2)
    else:
        d = d / float(code_max or np.nanmax(d) or 1.0)
    return np.nan_to_num(np.clip(d * 255, 0, 255)).round().astype(np.uint8)


def thumbnail(plane, *, max_width: int = 640, caption: str = "",
              code_max: float | None = None) -> ReportImage:
    """A block-averaged thumbnail of a ``Plane`` (data, x0_px, y0_px, step_px) for the report.

    The result keeps the sensor geometry: thumbnail pixel (i, j) sits at the centre of its
    block of plane pixels.
    """
    data = np.asarray(plane.data)
    h, w = data.shape[:2]
    k = max(1, int(np.ceil(w / max_width)))
    hh, ww = (h // k) * k, (w // k) * k
    from skimage.measure import block_reduce

    small = block_reduce(data[:hh, :ww].astype(np.float64), (k, k), np.mean).astype(
        data.dtype if data.dtype.kind == "f" else np.float64)
    if data.dtype.kind != "f":
        small = small.round()
    step = float(plane.step_px)
    x0 = float(plane.x0_px) + step * (k - 1) / 2
    y0 = float(plane.y0_px) + step * (k - 1) / 2
    disp = _display_uint8(small if data.dtype.kind == "f" else small.astype(np.int64),
                          code_max=code_max)
    return ReportImage(disp, x0, y0, step * k, caption)


def _crop(plane, x_px: float, y_px: float, half_px: float, *, code_max=None,
          caption: str = "") -> ReportImage | None:
    """A full-resolution crop of a plane around a sensor point (None outside the plane)."""
    step = float(plane.step_px)
    j = round((x_px - plane.x0_px) / step)
    i = round((y_px - plane.y0_px) / step)
    n = int(np.ceil(half_px / step))
    h, w = np.asarray(plane.data).shape[:2]
    i0, i1, j0, j1 = max(0, i - n), min(h, i + n + 1), max(0, j - n), min(w, j + n + 1)
    if i1 <= i0 or j1 <= j0:
        return None
    data = np.asarray(plane.data)[i0:i1, j0:j1]
    return ReportImage(_display_uint8(data, code_max=code_max),
                         float(plane.x0_px) + step * j0, float(plane.y0_px) + step * i0, step,
                         caption)


def _edge_table(post) -> Columns | None:
    """The posterior's edges table as columns: its ``edge_columns`` (no pandas), else the
    DataFrame ``edges`` (the example report's, an older result)."""
    cols = getattr(post, "edge_columns", None)
    if cols is None:
        cols = getattr(post, "edges", None)
    return None if cols is None else Columns.from_frame(cols)


def _edge_xy(edges, cameras_by_image: Mapping[str, Any]):
    """Sensor (x, y) of every edge from its signed azimuth, radius and its image's camera."""
    x = np.full(len(edges), np.nan)
    y = np.full(len(edges), np.nan)
    img = (np.asarray(edges["image"]).astype(str) if "image" in edges
           else np.array([""] * len(edges)))
    sign = np.sign(np.asarray(edges["azimuth_deg"], float)) if "azimuth_deg" in edges else 1.0
    r = np.abs(np.asarray(edges["r_px"], float))
    for name, cam in cameras_by_image.items():
        sel = img == str(name)
        # a direction to the camera's left (azimuth > 0) is imaged left of the centre
        off = -np.broadcast_to(sign, r.shape)[sel] * r[sel]
        x[sel] = cam.centre_x_px + np.cos(cam.roll_rad) * off
        y[sel] = cam.centre_y_px + np.sin(cam.roll_rad) * off
    return x, y



#: a mapping image the store cannot read: the thumbnail and zoom are left out, saying why
_IMAGE_ERRORS = (MeasureError, OSError)


def inputs_from_run(*, session=None, response=None, mapping=None, illumination=None,
                    images=None, notes: Sequence[str] = (), points=None,
                    versions: Mapping[str, str] | None = None,
                    date: str | None = None) -> ReportInputs:
    """:class:`ReportInputs` from the stage results of one run (all optional).

    Parameters
    ----------
    session : measure.session.Session, optional
    response : measure.response.ResponseCurve, optional
    mapping : object with ``posterior`` (MappingPosterior or the points posterior),
        ``cameras`` and ``source`` (the pipeline's MappingOutcome), or a MappingPosterior
        itself, optional
    illumination : measure.illumination.IlluminationProfile, optional
    images : the pipeline's image store (``sha256(path)``, ``load(shots, channels, label=)``),
        for the files' hashes and the mapping thumbnail, optional
    notes : sequence of str
        The run's warnings (shown in the Warnings section).

    A stage that did not run (None) leaves its part out. An input that is missing for a
    reason the run knows (an image the store cannot read) is left out with a warning
    saying so. A stage result without a field this reads raises ``AttributeError``: a
    renamed field is a programming error, not a figure to drop silently.
    """
    warnings = [str(n) for n in notes]
    post = getattr(mapping, "posterior", mapping)
    board = None
    if post is not None and getattr(mapping, "source", "tape") == "points":
        points = points if points is not None else post
        post = None
    elif post is not None and getattr(mapping, "source", "tape") == "board":
        board, post = board_inputs(post), None
    return ReportInputs(
        session=None if session is None else session_info(session, images),
        versions=versions or collect_versions(),
        date=date or _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        response=None if response is None else response_inputs(response),
        mapping=None if post is None else mapping_inputs(post, mapping, session, images,
                                                         warnings),
        illumination=None if illumination is None else illumination_inputs(illumination,
                                                                            session),
        points=None if points is None else PointsInputs(
            table=points.table, notes=tuple(getattr(points, "notes", ()) or ())),
        board=board, warnings=tuple(warnings))


def session_info(session, images=None) -> SessionInfo:
    """The session's description and its input files (with their hashes from ``images``)."""
    files = []
    shots = session.shots() if callable(session.shots) else session.shots
    for sh in shots:
        sha = images.sha256(sh.path) if images is not None and _is_file(sh.path) else ""
        files.append(FileRecord(sh.file, sha, sh.kind, sh.exposure_s,
                                "manifest" if sh.exposure_s is not None
                                else "EXIF (or none)", sh.rotation_deg))
    for spec in session.points:
        files.append(FileRecord(str(spec.image or spec.file), "", "points"))
    prot = session.protocol
    return SessionInfo(name=session.name, lens=session.lens_model,
                       camera=session.camera_model, camera_kind=session.camera_kind,
                       f_number=session.f_number, pixel_pitch_mm=session.pixel_pitch_mm,
                       protocol_name=prot.name, protocol_source=str(prot.source or "") or None,
                       folder=str(session.root), files=tuple(files))


def _is_file(path) -> bool:
    from pathlib import Path

    return Path(path).is_file()


def response_inputs(response) -> ResponseInputs:
    """The response curve and the binned residual profile of its reference channel."""
    ref = "green" if "green" in response.exposure else next(iter(response.exposure))
    prof = (response.residuals or {}).get(ref)
    return ResponseInputs(
        np.asarray(response.codes), dict(response.exposure),
        residual_codes=None if prof is None else np.asarray(prof.code, float),
        residuals=None if prof is None else np.asarray(prof.median, float),
        residual_rms=None if prof is None else np.asarray(prof.rms, float),
        residual_label=f"{ref} residual (ln exposure)", method=response.method,
        notes=tuple(response.notes or ()))


def mapping_inputs(post, mapping, session, images, warnings: list[str]) -> MappingInputs:
    """The posterior, its edges (with sensor x, y) and the first mapping image's views."""
    edges = _edge_table(post)
    cams = list(getattr(mapping, "cameras", None) or post.cameras or ())
    shots = list(session.mapping) if session is not None else []
    by_image = {sh.file: c for sh, c in zip(shots, cams, strict=False)}
    if edges is not None and len(edges) and not {"x_px", "y_px"} <= set(edges.columns):
        x, y = _edge_xy(edges, by_image)
        edges = edges.with_columns(x_px=x, y_px=y)
    thumb = zoom = centre = zoom_half = None
    if images is not None and shots:
        try:
            thumb, zoom, centre, zoom_half = _mapping_views(images, shots[0], edges,
                                                            by_image.get(shots[0].file))
        except _IMAGE_ERRORS as exc:
            warnings.append(f"report: mapping image left out ({type(exc).__name__}: {exc})")
    blk = post.block or {}
    return MappingInputs(
        edges=edges, samples=np.asarray(post.samples), param_names=tuple(post.param_names),
        tau=post.tau, n_steps=post.n_steps, converged=post.converged,
        pixel_pitch_mm=getattr(session, "pixel_pitch_mm", None),
        f_mm=(blk.get("focal_length_mm") or {}).get("value"),
        alpha=(blk.get("alpha") or {}).get("value"), image=thumb,
        image_name=shots[0].file if shots else None, rim_zoom=zoom,
        centre_xy_px=centre, zoom_half_px=zoom_half,
        chain=getattr(post, "chain", None),  # the sampler may keep only the samples
        notes=tuple(post.notes or ()))


def board_inputs(bm) -> BoardInputs:
    """The corners table, centre and chosen model of a board mapping (``BoardMapping``:
    ``table``, ``block``, ``notes``)."""
    blk = bm.block or {}
    centre = tuple(float((blk.get(k) or {}).get("value", np.nan))
                   for k in ("centre_x_px", "centre_y_px"))
    return BoardInputs(table=bm.table, centre_xy_px=centre,
                       model=str((blk.get("board") or {}).get("model", "alpha")),
                       notes=tuple(bm.notes or ()))


def _mapping_views(images, shot, edges, cam):
    """Thumbnail of a mapping image, the full-resolution zoom at its outermost used edge,
    the image centre and the zoom's half-size (sensor px)."""
    im = images.load([shot], ("green", "red", "blue"), label="mapping")[0]
    plane = im.planes["green"]
    code_max = None if im.linear else im.code_max
    thumb = thumbnail(plane, code_max=code_max, caption=f"{shot.file} (green, reduced)")
    centre = None if cam is None else (cam.centre_x_px, cam.centre_y_px)
    zoom = zoom_half = None
    if edges is not None and len(edges) and centre is not None:
        keep = edges["image"].astype(str) == shot.file
        if "channel" in edges:
            keep &= edges["channel"].astype(str) == "green"
        if "used" in edges:
            keep &= edges["used"].astype(bool)
        if keep.any():
            x, y = (np.asarray(edges[c], float)[keep] for c in ("x_px", "y_px"))
            kk = int(np.nanargmax(np.hypot(x - centre[0], y - centre[1])))
            zoom_half = 0.06 * im.width_px
            zoom = _crop(plane, float(x[kk]), float(y[kk]), zoom_half, code_max=code_max)
    return thumb, zoom, centre, zoom_half


def illumination_inputs(prof, session=None) -> IlluminationInputs:
    """The curve's table, the wall map as seen from the camera, and the exposure gains."""
    wall = ext = None
    if prof.wall is not None:
        wall, ext = _wall_as_seen(prof.wall)
    gains = None
    g = prof.gains
    shots = list(session.illumination) if session is not None else []
    if g is not None and len(g):
        names = [sh.file for sh in shots] if len(shots) == len(g) else [
            f"image {i + 1}" for i in range(len(g))]
        gains = dict(zip(names, (float(v) for v in g), strict=True))
    table = getattr(prof, "table_columns", None)
    table = prof.table if table is None else table
    return IlluminationInputs(table=table, wall=wall, wall_extent_deg=ext,
                              wall_labels=("wall azimuth ψ (°; to the left positive, "
                                           "as seen from the camera)", "elevation (°)"),
                              gains=gains,
                              angles_deg=tuple(float(a) for a in (prof.at_angles or {})),
                              notes=tuple(prof.notes or ()))


def _wall_as_seen(wm):
    """The wall map oriented as the camera sees it: to the left (ψ > 0) on the left, high
    elevation on top; and its extent (left, right, bottom, top), degrees."""
    az = np.asarray(wm.azimuth_deg, float)
    el = np.asarray(wm.elevation_deg, float)
    w = np.asarray(wm.relative, float)
    if az[0] < az[-1]:
        w, az = w[:, ::-1], az[::-1]
    if el[0] < el[-1]:
        w, el = w[::-1], el[::-1]
    return w, (float(az[0]), float(az[-1]), float(el[-1]), float(el[0]))
