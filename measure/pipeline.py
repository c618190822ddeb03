"""The orchestrator: composes the stages, caches them, writes the outputs atomically.

It holds no measurement logic: every number comes from a stage module. What it decides:

* which stages a session needs (a stage runs only when its inputs are present and its
  result is needed; every skip names its reason in ``results.json``);
* the stage cache in the output folder (never in the session): a stage's result is keyed
  by the content hashes of its input files, its settings, the results it depends on and
  the code's version, so an unchanged re-run decodes nothing, and changing one
  illumination image re-runs only the illumination and the report;
* the images each stage needs, decoded once, in parallel, and only the planes it uses.

Raw detection is by file extension (``RASTER_SUFFIXES`` are not raw; anything else is
handed to LibRaw), so that a cached run decides without decoding anything.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import importlib
import math
import os
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from measure import __version__
from measure.cache import CACHE_DIR, StageCache, run_key
from measure.errors import MeasureError, StageError, TapeNotFound
from measure.results import (
    SCHEMA,
    atomic_write_csv,
    atomic_write_json,
    atomic_write_text,
    dumps_json,
)
from measure.store import ImageStore, is_raw

STAGES = ("ingest", "response", "mapping", "illumination", "report")


# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class RunResult:
    """What :func:`run` returns: the results document and every stage's own result.

    ``response``, ``mapping``, ``illumination`` and ``points`` are the stage dataclasses
    (None where the stage did not run); ``edges`` and ``illumination_curve`` are the
    pandas tables behind ``edges.csv`` and ``illumination.csv``.
    """

    session: Any
    out_dir: Path
    results: dict
    stages: dict
    response: Any = None
    mapping: Any = None
    illumination: Any = None
    points: Any = None
    exit_code: int = 0
    error_line: str | None = None
    timings_s: dict = field(default_factory=dict)
    notes: tuple = ()

    @property
    def edges(self):
        """edges.csv as a pandas DataFrame (made when first asked for)."""
        return getattr(getattr(self.mapping, "posterior", None), "edges", None)

    @property
    def illumination_curve(self):
        """illumination.csv as a pandas DataFrame (made when first asked for)."""
        return getattr(self.illumination, "table", None)


# --------------------------------------------------------------------------- helpers


def _linear_plane(img, channel: str, curve, *, per_second: bool):
    """The plane of ``img`` in linear relative exposure (float32; NaN where unusable)."""
    import numpy as np

    plane = img.planes[channel]
    if img.linear:
        data = plane.data.astype(np.float32, copy=True)
    else:
        data = curve.linearize(plane.data, channel if channel in curve.exposure else "green")
        data = np.asarray(data, dtype=np.float32)
    if plane.valid is not None:
        data = np.where(plane.valid, data, np.float32(np.nan))
    if per_second and img.exposure_s:
        data /= np.float32(img.exposure_s)
    return dataclasses.replace(plane, data=data, valid=np.isfinite(data))


def _status_of(exc: BaseException) -> str:
    return f"failed: {exc}"


# --------------------------------------------------------------------------- stages


def _response_stage(ctx) -> tuple[str, Any, dict | None]:
    """(status, ResponseCurve or None, results block or None)."""
    from measure import response as resp

    ctx.warm.wait("response")
    s = ctx.session
    shots = [*s.mapping, *s.illumination]
    needs = any(not is_raw(x.path) for x in shots)
    method = ctx.options.get("response_method") or resp.DEFAULT_METHOD

    if s.bracket and all(is_raw(b.path) for b in s.bracket):
        key = ctx.cache.key("linearity", [ctx.images.sha256(b.path) for b in s.bracket],
                            [b.exposure_s for b in s.bracket])
        hit, check = ctx.cache.load("linearity", key)
        if not hit:
            imgs = _images(ctx, s.bracket, ("green",), "bracket")
            planes = [im.planes["green"] for im in imgs]
            check = resp.check_linearity([p.data for p in planes],
                                         [im.exposure_s for im in imgs],
                                         [p.valid for p in planes])
            ctx.cache.store("linearity", key, check)
        block = {"linear": True, "method": "raw",
                 "linearity_max_deviation": float(check.max_deviation)}
        return "skipped: raw files are linear", None, block

    if s.bracket:
        exposures = [b.exposure_s for b in s.bracket]
        key = ctx.cache.key("response", [ctx.images.sha256(b.path) for b in s.bracket],
                            exposures, method)
        hit, curve = ctx.cache.load("response", key)
        status = "cached" if hit else "ran"
        if not hit:
            curve = _solve_bracket(ctx, s.bracket, method)
            ctx.cache.store("response", key, curve)
        return status, curve, _response_block(curve, source=None)

    if s.reuse_response is not None:
        src = s.reuse_response
        if src.is_file():
            key = ctx.cache.key("response", ctx.images.sha256(src), "csv")
            hit, curve = ctx.cache.load("response", key)
            if not hit:
                curve = resp.read_response_csv(src)
                ctx.cache.store("response", key, curve)
        else:
            from measure.session import load_session

            other = load_session(src)
            if not other.bracket:
                raise StageError(f"session.toml: reuse.response = {src} has no [[bracket]]")
            exposures = [b.exposure_s for b in other.bracket]
            key = ctx.cache.key("response", [ctx.images.sha256(b.path) for b in other.bracket],
                                exposures, method)
            hit, curve = ctx.cache.load("response", key)
            if not hit:
                curve = _solve_bracket(ctx, other.bracket, method)
                ctx.cache.store("response", key, curve)
        return ("cached" if hit else "ran"), curve, _response_block(curve, source=str(src))

    if needs:
        first = next(x for x in shots if not is_raw(x.path))
        raise StageError(f"session.toml: {first.file} is not raw and needs a camera response: "
                         "add [[bracket]] images or reuse.response")
    return ("skipped: raw files are linear" if shots else "skipped: no bracket images"), None, (
        {"linear": True, "method": "raw"} if shots else None)


def _solve_bracket(ctx, bracket, method):
    from measure import response as resp

    imgs = _images(ctx, bracket, ("green", "red", "blue"), "bracket")
    frames = {ch: [im.planes[ch].data for im in imgs] for ch in ("green", "red", "blue")}
    missing = [im.file for im in imgs if im.exposure_s is None]
    if missing:
        raise StageError(f"session.toml: [[bracket]] {missing[0]} has no exposure_s and its "
                         "file has no EXIF exposure time")
    return resp.solve_response(frames, [im.exposure_s for im in imgs], bits=imgs[0].bits,
                               method=method, names=[im.file for im in imgs])


def _response_block(curve, *, source) -> dict:
    block = {"linear": False, "method": curve.method, "curve": "response.csv",
             "exposures_nominal_s": list(curve.exposures_nominal_s),
             "exposures_refined_s": list(curve.exposures_refined_s)}
    if getattr(curve, "residual_rms", None) is not None and math.isfinite(curve.residual_rms):
        block["residual_rms"] = float(curve.residual_rms)
    if source:
        block["reused_from"] = source
    if getattr(curve, "notes", None):
        block["notes"] = list(curve.notes)
    return block


@dataclass(frozen=True)
class MappingOutcome:
    """The mapping a session uses: this session's fit, a points fit, or a reused one."""

    block: dict
    cameras: tuple  # CameraModel per mapping image
    posterior: Any = None
    source: str = "tape"
    frame_px: tuple[int, int] | None = None  # (width, height) of the pictures measured

    @property
    def edges(self):
        """The edges table: the tape posterior's columns (no pandas), or another
        posterior's DataFrame."""
        cols = getattr(self.posterior, "edge_columns", None)
        return cols if cols is not None else getattr(self.posterior, "edges", None)

    @property
    def camera(self):
        """One camera for the other stages: the median centre and roll of all images."""
        import numpy as np

        from measure.model import CameraModel

        c = self.cameras
        return CameraModel(float(np.median([m.centre_x_px for m in c])),
                           float(np.median([m.centre_y_px for m in c])),
                           float(np.median([m.roll_rad for m in c])),
                           float(c[0].f_px), float(c[0].alpha))


def _camera_entries(cameras, shots) -> list[dict]:
    return [{"image": sh.file, "centre_x_px": float(m.centre_x_px),
             "centre_y_px": float(m.centre_y_px), "roll_deg": math.degrees(m.roll_rad)}
            for m, sh in zip(cameras, shots, strict=False)]


MIN_TAPE_HALFHEIGHT = 3.0  # plane pixels across half the tape, at least, for the edge fits


def _fit_tape(ctx, session, curve, *, read_walls_ahead: bool = False) -> MappingOutcome:
    """The tape's edges on every mapping picture and the mapping posterior from them
    (``read_walls_ahead``: the wall pictures start decoding as the posterior is sampled,
    :func:`_read_walls_ahead`)."""
    ctx.warm.wait("mapping")
    from measure.mapping import edges as edg
    from measure.mapping import geometry

    channels = ("green", "red", "blue")
    imgs = _images(ctx, session.mapping, _mapping_channels(session), "mapping")
    eopts = ctx.options["knobs"].get("edges", {})

    def green_of(j):
        """Picture j's geometry, a note (None: the green plane), its green edges, seed."""
        im, note = imgs[j], None
        green = _linear_plane(im, "green", curve, per_second=False)
        geo = failure = None
        try:
            geo = geometry.find_geometry(green, width_px=im.width_px, height_px=im.height_px,
                                         image=im.file)
        except TapeNotFound as exc:
            failure = exc
        thin = geo is not None and geo.tape_halfheight_px < MIN_TAPE_HALFHEIGHT * green.step_px
        if green.step_px > 1 and "green_full" in im.planes and (failure is not None or thin):
            # a small raw frame: the 2×2 green plane has too few rows across the tape; the
            # green at every site (interpolated at the red and blue sites) has twice as many
            green = _linear_plane(im, "green_full", curve, per_second=False)
            geo = geometry.find_geometry(green, width_px=im.width_px, height_px=im.height_px,
                                         image=im.file)
            note = (f"{im.file}: the tape is {2 * geo.tape_halfheight_px:.1f} px high, too "
                    "few rows of 2×2 green blocks; edges measured on the green of every site "
                    "(the red and blue sites' green interpolated)")
        elif failure is not None:
            raise failure
        es, seed = edg.trace_edges(green, geo, image=im.file, channel="green", **eopts)
        return geo, note, es, seed

    def colour_of(job):
        j, ch = job
        try:   # seeded by green's windows and fits: the same tape, shifted a fraction of a px
            return edg.find_edges(_linear_plane(imgs[j], ch, curve, per_second=False),
                                  geos[j], image=imgs[j].file, channel=ch,
                                  like=seeds[j], **eopts)
        except MeasureError:
            return None

    # the pictures are independent: two threads (their numpy and OpenCV work runs without
    # the GIL), each picture's geometry and green edges first; its colour channels start
    # from its green fit
    with ThreadPoolExecutor(max_workers=min(2, os.cpu_count() or 1)) as pool:
        greens_found = list(pool.map(green_of, range(len(imgs))))
        geos = [geo for geo, _n, _es, _sd in greens_found]
        seeds = [sd for _g, _n, _es, sd in greens_found]
        jobs = [(j, ch) for ch in channels[1:] for j in range(len(imgs))]
        found = dict(zip(jobs, pool.map(colour_of, jobs), strict=True))
    found.update({(j, "green"): es for j, (_g, _n, es, _sd) in enumerate(greens_found)})
    full_notes = [note for _g, note, _es, _sd in greens_found if note]
    sets = {ch: [found[j, ch] for j in range(len(imgs))] for ch in channels}
    extents = [picture_extent(geo, es) for geo, es in zip(geos, sets["green"], strict=True)]
    p = session.protocol
    ctx.warm.wait("posterior")
    from measure.mapping import posterior as fit

    if read_walls_ahead:
        _read_walls_ahead(ctx)
    post = fit.fit_mapping(
        sets["green"], pixel_pitch_mm=session.pixel_pitch_mm,
        table_radius_mm=p.table_diameter_m * 500.0, square_deg=p.square_deg,
        pupil_offset_mm=session.pupil_offset_mm, rig=fit.RigPriors(**session.rig_priors()),
        rotations_deg=[sh.rotation_deg for sh in session.mapping], seed=ctx.options["seed"],
        angles_deg=tuple(a for a in p.report_angles_deg if a <= p.compression_angle_deg),
        red_sets=sets["red"] if all(sets["red"]) else None,
        blue_sets=sets["blue"] if all(sets["blue"]) else None, picture_extent_px=extents,
        **{"systematic": fit.IMAGE_SYSTEMATIC, **ctx.options["knobs"].get("fit", {})})
    block = dict(post.block)
    cameras, notes = _centres_for_other_stages(post, geos)
    if notes and isinstance(block.get("images"), list):
        from measure.results import estimate_from_normal

        imgs_block = [dict(e) for e in block["images"]]
        for j, (cam, old) in enumerate(zip(cameras, post.cameras, strict=False)):
            if cam is not old and j < len(imgs_block):
                # the image circle's centre, to about a pixel (docs/method.md)
                imgs_block[j]["centre_x_px"] = estimate_from_normal(cam.centre_x_px, 1.0)
                imgs_block[j]["centre_y_px"] = estimate_from_normal(cam.centre_y_px, 1.0)
                imgs_block[j]["centre_source"] = "image circle"
        block["images"] = imgs_block
    block.setdefault("cameras", _camera_entries(cameras, session.mapping))
    notes = full_notes + notes
    if notes:
        block["notes"] = list(block.get("notes", [])) + notes
    return MappingOutcome(block=block, cameras=tuple(cameras), posterior=post)


CENTRE_TRUST_PX = 3.0   # s_c's 95 % interval wider than this: the tape cannot place the centre


def _centres_for_other_stages(post, geos) -> tuple[list, list[str]]:
    """The image centre each image's camera model gives the other stages.

    Near f-theta (α ≈ 0) with the pupil at the table's centre, equally spaced squares make
    the centre along the tape and the pattern phase one parameter: the edges cannot place
    the centre (f and α are unaffected). Where the posterior of s_c is that wide and the
    image circle shows, the circle's centre (projected onto the tape line) is used for the
    illumination's field angles instead, and said so.
    """
    import dataclasses as _dc

    import numpy as np

    cams, notes = list(post.cameras), []
    for j, (cam, geo) in enumerate(zip(cams, geos, strict=False)):
        name = f"s_c_px[{j}]"
        if name not in post.param_names or not math.isfinite(geo.circle_radius_px):
            continue
        sc = post.samples[:, list(post.param_names).index(name)]
        lo, hi = np.quantile(sc, [0.025, 0.975])
        if hi - lo > CENTRE_TRUST_PX:
            cams[j] = _dc.replace(cam, centre_x_px=float(geo.line_x_px),
                                  centre_y_px=float(geo.line_y_px))
            notes.append(f"image {j + 1}: the tape's edges place the centre only to "
                         f"±{(hi - lo) / 2:.1f} px (α near 0); the image circle's centre is "
                         "used for the field angles")
    return cams, notes


def picture_extent(geo, edge_set) -> tuple[float, float]:
    """Where the picture ends along the tape line, in ``edge_set``'s s coordinates.

    The frame's border (pixel centres −0.5 … W − 0.5) and, where an image circle shows,
    the circle, whichever comes first on each side.
    """
    ox, oy, roll = edge_set.origin_x_px, edge_set.origin_y_px, edge_set.roll_rad
    ux, uy = math.cos(roll), math.sin(roll)
    lo, hi = -math.inf, math.inf
    for o, u, size in ((ox, ux, geo.width_px), (oy, uy, geo.height_px)):
        if abs(u) > 1e-12:
            a, b = (-0.5 - o) / u, (size - 0.5 - o) / u
            lo, hi = max(lo, min(a, b)), min(hi, max(a, b))
    r = geo.circle_radius_px
    if math.isfinite(r) and math.isfinite(geo.centre_x_px) and math.isfinite(geo.centre_y_px):
        dx, dy = ox - geo.centre_x_px, oy - geo.centre_y_px
        b = dx * ux + dy * uy
        disc = b * b - (dx * dx + dy * dy - r * r)
        if disc > 0:
            lo, hi = max(lo, -b - math.sqrt(disc)), min(hi, -b + math.sqrt(disc))
    return float(lo), float(hi)


def _mapping_key(ctx, session) -> str:
    return ctx.cache.key("mapping", [ctx.images.sha256(sh.path) for sh in session.mapping],
                         [sh.rotation_deg for sh in session.mapping], session.pixel_pitch_mm,
                         session.pupil_offset_mm, dataclasses.astuple(session.protocol)[2:],
                         sorted(session.rig_priors().items()),
                         ctx.response_key, ctx.options["seed"],
                         sorted(ctx.options["knobs"].get("edges", {}).items()),
                         sorted(ctx.options["knobs"].get("fit", {}).items()))


def _mapping_stage(ctx) -> tuple[str, MappingOutcome | None]:
    s = ctx.session
    if not s.mapping:
        _await_early(ctx)
    if s.mapping:
        key = _mapping_key(ctx, s)
        if not _will_compute(ctx, "mapping"):  # a cached outcome unpickles the posterior's
            ctx.warm.wait("posterior")         # classes: not while they are being imported
        hit, out = ctx.cache.load("mapping", key)
        if not hit:
            ctx.warm_figures()
            out = _fit_tape(ctx, s, ctx.response, read_walls_ahead=True)
            out = dataclasses.replace(out, frame_px=ctx.images.frame_size_px)
            ctx.cache.store("mapping", key, out)
        return ("cached" if hit else "ran"), out
    if getattr(s, "board", ()):
        return _board_stage(ctx)
    if getattr(s, "points", ()):
        return _points_stage(ctx)
    if s.reuse_mapping is not None:
        return _reused_mapping(ctx, s.reuse_mapping)
    return "skipped: no mapping images", None


def _points_stage(ctx) -> tuple[str, MappingOutcome]:
    from measure.mapping import points as pts
    from measure.model import CameraModel

    s = ctx.session
    spec = s.points[0]
    key = ctx.cache.key("points", ctx.images.sha256(spec.path), s.pixel_pitch_mm,
                        ctx.options["seed"])
    hit, out = ctx.cache.load("points", key)
    if not hit:
        table = pts.read_points_csv(spec.path)
        size = {}
        if getattr(spec, "image_path", None) is not None:
            img = ctx.images.load([_PseudoShot(spec.image, spec.image_path)], ("green",),
                                  label="points")[0]
            size = {"width_px": img.width_px, "height_px": img.height_px}
        post = pts.fit_points(table, pixel_pitch_mm=s.pixel_pitch_mm, seed=ctx.options["seed"],
                              **size)
        b = post.block
        cam = CameraModel(b["centre_x_px"]["value"], b["centre_y_px"]["value"], 0.0,
                          b["focal_length_mm"]["value"] / s.pixel_pitch_mm, b["alpha"]["value"])
        out = MappingOutcome(block=dict(b), cameras=(cam,), posterior=post, source="points")
        ctx.cache.store("points", key, out)
    return ("cached" if hit else "ran"), out


def _board_stage(ctx) -> tuple[str, MappingOutcome]:
    """Planar-board pictures ([target] + [[board]], docs/boards.md)."""
    from measure.mapping.board.stage import board_camera, measure_session_boards

    s = ctx.session
    key = ctx.cache.key("board", [ctx.images.sha256(sh.path) for sh in s.board], s.target,
                        s.pixel_pitch_mm, ctx.options["seed"])
    hit, out = ctx.cache.load("board", key)
    if not hit:
        bm = measure_session_boards(s, ctx.images, seed=ctx.options["seed"])
        out = MappingOutcome(block=dict(bm.block), cameras=(board_camera(bm),), posterior=bm,
                             source="board")
        ctx.cache.store("board", key, out)
    return ("cached" if hit else "ran"), out


@dataclass(frozen=True)
class _PseudoShot:
    file: str
    path: Path
    exposure_s: float | None = None


def _reused_mapping(ctx, src: Path) -> tuple[str, MappingOutcome]:
    import json

    from measure.model import CameraModel

    pitch = ctx.session.pixel_pitch_mm
    if src.is_file():
        try:
            doc = json.loads(src.read_text())
            block = doc["mapping"]
            f_px = block["focal_length_mm"]["value"] / pitch
            alpha = block["alpha"]["value"]
            cams = tuple(CameraModel(c["centre_x_px"], c["centre_y_px"],
                                     math.radians(c["roll_deg"]), f_px, alpha)
                         for c in block["cameras"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise StageError(f"{src}: not a results.json with a mapping and its cameras "
                             f"({type(exc).__name__}: {exc})") from None
        if not cams:
            raise StageError(f"{src}: mapping.cameras is empty")
        block = dict(block, reused_from=str(src))
        return "ran", MappingOutcome(block=block, cameras=cams, source="reused")
    from measure.session import load_session

    other = load_session(src)
    if not other.mapping:
        raise StageError(f"session.toml: reuse.mapping = {src} has no [[mapping]] images")
    sub = _Context(other, ctx.cache, ctx.images, ctx.options, ctx.progress, warm=ctx.warm,
                   early=ctx.early)
    sub.response, sub.response_key = ctx.response, ctx.response_key
    if any(not is_raw(sh.path) for sh in other.mapping) and ctx.response is None:
        _, curve, _ = _response_stage(sub)
        sub.response = curve
    key = _mapping_key(ctx, other)
    hit, out = ctx.cache.load("mapping", key)
    if not hit:
        out = _fit_tape(sub, other, sub.response)
        ctx.cache.store("mapping", key, out)
    out = dataclasses.replace(out, block=dict(out.block, reused_from=str(src)), source="reused")
    return "ran", out


def _wall_loader(ctx, k: int, shot):
    """A callable giving the linear green plane of wall picture k (decoded, not kept):
    as read ahead (:func:`_read_walls_ahead`), else decoded here."""
    def load():
        ahead = ctx.walls_ahead
        img = ahead.take(k) if ahead is not None else None
        if img is None:
            img = ctx.images.read(shot, ("green",))
        return _linear_plane(img, "green", ctx.response, per_second=True)
    return load


#: the decoded wall pictures held ahead of the illumination stage, at most (bytes): all
#: 18 of a 2000×1312 JPEG session (2.6 MB each), eleven of a 24 MP JPEG's (24 MB each)
WALL_READ_AHEAD_BYTES = 256 * 2**20


def _read_walls_ahead(ctx) -> None:
    """Start decoding the wall pictures in the background, in the order the illumination
    stage bins them, when that stage will compute.

    Started as the mapping posterior is sampled: the sampler is one GIL-bound thread, so
    the other core is idle, and OpenCV's decoders release the GIL. At most
    :data:`WALL_READ_AHEAD_BYTES` are held until the stage takes them; the stage closes
    the read-ahead when it ends (:func:`_illumination_step`).

    Raw walls are not read ahead: LibRaw's decode (through rawpy) holds the GIL much of
    the time. A pure-Python thread ran at 0.43 of its speed beside a 24 MP DNG's decode
    (0.68 beside a 2000×1312 JPEG's), and read ahead the 24 MP session's mapping stage took
    7.1 s against 5.2 s for 0.5 s saved in its illumination stage. On s28 (JPEG) the
    fresh run went 5.19 → 5.06 s (bench, fastest of alternated rounds)."""
    s = ctx.session
    if (ctx.walls_ahead is None and s.illumination and _will_compute(ctx, "illumination")
            and not any(is_raw(sh.path) for sh in s.illumination)):
        ctx.walls_ahead = ctx.images.read_ahead(s.illumination, ("green",),
                                                budget_bytes=WALL_READ_AHEAD_BYTES)


def _illumination_stage(ctx) -> tuple[str, Any]:
    from measure import illumination as ill

    ctx.warm.wait("illumination")
    s = ctx.session
    if not s.illumination:
        return "skipped: no illumination images", None
    if ctx.mapping is None:
        raise StageError("session.toml: illumination needs the image geometry: add [[mapping]] "
                         "images or reuse.mapping")
    cam = ctx.mapping.camera
    opts = (bool(ctx.options["allow_uncorrected"]), ctx.options["seed"],
            sorted(ctx.options["knobs"].get("illumination", {}).items()))
    key = ctx.cache.key("illumination", [ctx.images.sha256(sh.path) for sh in s.illumination],
                        [sh.rotation_deg for sh in s.illumination],
                        [sh.exposure_s for sh in s.illumination],
                        dataclasses.astuple(cam), s.protocol.report_angles_deg,
                        ctx.response_key, opts)
    hit, prof = ctx.cache.load("illumination", key)
    if not hit:
        ctx.warm_figures()
        # streamed: each wall picture is decoded, linearised, binned and released in the
        # fit (two at a time), never all held (no other stage reads them)
        prof = ill.fit_illumination(
            [_wall_loader(ctx, k, sh) for k, sh in enumerate(s.illumination)],
            [math.radians(sh.rotation_deg) for sh in s.illumination], cam,
            angles_deg=tuple(s.protocol.report_angles_deg), allow_uncorrected=opts[0],
            seed=opts[1], **{"systematic": 0.0 if all(is_raw(sh.path) for sh in s.illumination)
                             else ill.NONRAW_SYSTEMATIC,
                             **ctx.options["knobs"].get("illumination", {})})
        ctx.cache.store("illumination", key, prof)
    return ("cached" if hit else "ran"), prof


# --------------------------------------------------------------------------- the run


@dataclass
class _Context:
    session: Any
    cache: StageCache
    images: ImageStore
    options: dict
    progress: Any = None
    response: Any = None
    response_key: str = ""
    mapping: MappingOutcome | None = None
    figure_pool: Any = None
    figure_memo: dict | None = None
    warm: _Warmup = field(default_factory=lambda: _Warmup(()))
    early: dict = field(default_factory=dict)   # label → (shots, channels, Future)
    walls_ahead: Any = None                     # the wall pictures' ReadAhead, if started

    def prefetch_figures(self, results: dict) -> None:
        """Submit the response and mapping figures to the pool now (see
        :func:`measure.report.prefetch_figures`): they are drawn while the illumination
        stage keeps this process busy, and the report takes the ones it still needs."""
        if not self.figure_pool:
            return
        from measure import report

        self.warm.wait("report")
        inputs = report.inputs_from_run(session=self.session, response=self.response,
                                        mapping=self.mapping, images=self.images)
        self.figure_memo = report.prefetch_figures(results, inputs, self.figure_pool)

    def warm_figures(self) -> None:
        """Start the report's figure workers now, if any were asked for (idempotent).

        By default there are none: the figures (numpy → SVG, ~0.3 s CPU for a full
        session) are drawn in this process when the report asks for them, cheaper than a
        fork. ``MEASURE_FIGURE_WORKERS=N`` (N ≥ 2) forks N workers here, before the
        stages' threads start, and the mapping's figures are drawn ahead in them.
        """
        if self.figure_pool is not None:
            return
        with self.warm.gate:  # never fork while another thread is inside an import
            self._start_figure_pool()

    def _start_figure_pool(self) -> None:
        from measure.report.pool import figure_pool

        try:
            n = int(os.environ.get("MEASURE_FIGURE_WORKERS", "0") or 0) or None
        except ValueError:
            n = None
        pool = figure_pool(n) if n != 1 else None
        if pool is None:
            self.figure_pool = False
            return
        from measure.report.pool import warm_worker

        try:
            for _ in range(pool._max_workers):
                pool.submit(warm_worker)  # starts the workers; they import the figures now
        except (RuntimeError, AssertionError, OSError):  # cannot fork here: draw in turn
            pool.shutdown(wait=False, cancel_futures=True)
            self.figure_pool = False
            return
        self.figure_pool = pool


# --------------------------------------------------------------------------- start-up

#: the modules each part of a run imports, in the order a tape session needs them
_STAGE_MODULES = {
    "decode": ("measure.ingest.decode",),
    "response": ("measure.response.solve",),
    "mapping": ("measure.mapping.geometry", "measure.mapping.edges"),
    "posterior": ("measure.mapping.posterior",),
    "illumination": ("measure.illumination.fit",),
    "report": ("measure.report.page", "measure.report.inputs", "measure.report.figures",
               "contourpy", "measure.export.section"),
}


class _Warmup:
    """The heavy modules the later stages need, imported in a background thread while the
    first pictures decode (the decoders release the GIL), so the stages do not wait on them.

    Each group (``_STAGE_MODULES``) sets its event once imported; a stage calls
    :meth:`wait` for its group before it imports from it, so two threads never import the
    same module at once (a cycle between two imports would hand one of them a half-made
    module). :attr:`gate` is held during each import: a fork (the figure workers) takes
    it, so no child inherits a module lock held by this thread. An import that fails here
    is left to the stage, which imports it again and reports its error as before. The
    report's group also starts lensfun's camera lookup (the Exports section) in a child
    process.
    """

    def __init__(self, groups, camera_model: str | None = None):
        self.gate = threading.Lock()
        self.groups = tuple(groups)
        self.cpu_s: dict[str, float] = {}
        self._done = {g: threading.Event() for g in self.groups}
        self._camera = camera_model
        self._thread = threading.Thread(target=self._run, name="measure-warmup", daemon=True)

    @classmethod
    def for_session(cls, s) -> _Warmup:
        """Started on the groups the session's stages use."""
        wanted = {"decode": True, "response": bool(s.bracket or s.reuse_response),
                  "mapping": bool(s.mapping), "posterior": bool(s.mapping),
                  "illumination": bool(s.illumination), "report": True}
        warm = cls([g for g in _STAGE_MODULES if wanted[g]], s.camera_model)
        warm._thread.start()
        return warm

    def _run(self) -> None:
        for group in self.groups:
            t0 = time.thread_time()
            try:
                for name in _STAGE_MODULES[group]:
                    with self.gate:
                        importlib.import_module(name)
                if group == "report" and self._camera:
                    with self.gate:
                        from measure.export.lensfun import look_up_in_background

                        look_up_in_background(self._camera)
            except Exception:  # the stage imports it again and says why
                pass
            finally:
                self.cpu_s[group] = time.thread_time() - t0
                self._done[group].set()

    def wait(self, group: str) -> None:
        """Block until ``group`` is imported (at once when it is not being imported)."""
        done = self._done.get(group)
        if done is not None:
            done.wait()


def _will_compute(ctx, stage: str) -> bool:
    """True when ``stage`` certainly computes: no cache, or no entry of it at all (the
    cache keeps one entry per stage)."""
    return not ctx.cache.enabled or not any(ctx.cache.folder.glob(f"{stage}-*.pkl"))


def _computes_any(ctx) -> bool:
    """True when one of the session's fitting stages certainly computes (see above)."""
    s = ctx.session
    parts = {"response": s.bracket, "mapping": s.mapping, "illumination": s.illumination,
             "board": getattr(s, "board", ()), "points": getattr(s, "points", ())}
    return any(_will_compute(ctx, st) for st, shots in parts.items() if shots)


def _mapping_channels(session) -> tuple[str, ...]:
    """The planes the tape fit decodes: raw pictures add the green of every site."""
    extra = ("green_full",) if any(is_raw(sh.path) for sh in session.mapping) else ()
    return ("green", "red", "blue", *extra)


def _start_early_decode(ctx) -> None:
    """Decode now, in one background thread (each decode on the store's threads), the
    pictures of the first stages that will compute: the bracket, then the tape pictures.

    They decode while the stages' modules import; a stage takes them with :func:`_images`.
    The store is never used from two threads at once: anything else waits for these first
    (:func:`_await_early`)."""
    s = ctx.session
    todo = []
    if s.bracket and _will_compute(ctx, "linearity" if all(is_raw(b.path) for b in s.bracket)
                                   else "response"):
        raw = all(is_raw(b.path) for b in s.bracket)
        todo.append(("bracket", s.bracket, ("green",) if raw else ("green", "red", "blue")))
    if s.mapping and _will_compute(ctx, "mapping"):
        todo.append(("mapping", s.mapping, _mapping_channels(s)))
    if not todo:
        return
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="measure-decode")
    for label, shots, channels in todo:
        ctx.early[label] = (tuple(shots), channels,
                            pool.submit(ctx.images.load, shots, channels, label=label))
    pool.shutdown(wait=False)


def _images(ctx, shots, channels: tuple[str, ...], label: str) -> list:
    """``ctx.images.load(shots, channels)``, taken from the early decode where it has them."""
    early = ctx.early.pop(label, None)
    if early is not None and early[0] == tuple(shots) and early[1] == channels:
        return early[2].result()
    _await_early(ctx)
    return ctx.images.load(shots, channels, label=label)


def _await_early(ctx) -> None:
    """Wait for the early decodes still running (their errors come with their stage)."""
    for _, _, fut in list(ctx.early.values()):
        fut.exception()


def default_out_dir(session) -> Path:
    return Path("reports") / session.name


def _progress_factory(quiet: bool):
    if quiet:
        return None
    from tqdm import tqdm

    return lambda **kw: tqdm(leave=False, file=sys.stderr, **kw)


def run(session, out=None, *, use_cache: bool = True, quiet: bool = True,
        allow_uncorrected: bool = False, response_method: str | None = None,
        seed: int = 0, stage_options: dict | None = None, replay: bool = False) -> RunResult:
    """Measure one session folder and write its outputs.

    Parameters
    ----------
    session : str or Path or Session
        The session folder (holding ``session.toml``), or a loaded Session.
    out : str or Path, optional
        Output folder; default ``reports/<name>/``.
    use_cache : bool
        Reuse stage results cached in ``OUT/.cache`` (keyed by content and code version).
    quiet : bool
        No progress bars.
    stage_options : dict, optional
        Accuracy knobs handed to the stage functions, by stage: ``{"edges": {...},
        "fit": {...}, "illumination": {...}}`` (keyword arguments of ``find_edges``,
        ``fit_mapping`` and ``fit_illumination``; part of the cache keys). ``measure bench``
        sweeps them.
    replay : bool
        When the session, its images, the options and the code are all unchanged since
        the last successful run into ``out``, rewrite that run's outputs from the cache
        (:meth:`measure.cache.StageCache.replay`) and return a RunResult without stage
        objects (``measure run`` does; the API default loads every stage result).

    Returns
    -------
    RunResult
        ``results`` (the results.json dict), ``stages``, and the stage results
        (``response``, ``mapping``, ``illumination``; ``edges`` and
        ``illumination_curve`` as pandas tables). ``exit_code`` is 0 when every stage
        the session asks for succeeded; ``error_line`` names the first failure.

    Raises
    ------
    MeasureError
        When the session itself cannot be loaded (bad manifest): nothing is written.
    """
    t_start = time.perf_counter()
    s, out_dir = _open(session, out)
    progress = _progress_factory(quiet)
    ctx = _Context(s, StageCache(out_dir / CACHE_DIR, enabled=use_cache),
                   ImageStore(progress=progress, f_number=s.f_number),
                   {"allow_uncorrected": allow_uncorrected, "response_method": response_method,
                    "seed": seed, "knobs": {k: dict(v) for k, v in (stage_options or {}).items()}},
                   progress)
    key = run_key(ctx.cache, s, ctx.options, ctx.images.sha256) if replay else None
    replayed = ctx.cache.replay(key, out_dir)
    if replayed is not None:
        return _replayed(s, out_dir, replayed, t_start)
    since = time.time()
    if _computes_any(ctx):
        ctx.warm_figures()  # forked first, while this process has no other thread
    ctx.warm = _Warmup.for_session(s)
    _start_early_decode(ctx)
    ledger = _Ledger()
    ledger.attempt("ingest", lambda: _ingest_step(ctx, ledger))
    if ledger.stages.get("ingest", "ran") == "ran":
        ledger.attempt("response", lambda: _response_step(ctx, ledger))
    ledger.attempt("mapping", lambda: _mapping_step(ctx, ledger))
    _await_early(ctx)
    prof = ledger.attempt("illumination", lambda: _illumination_step(ctx, ledger))

    results = _results_document(ctx, ledger)
    notes = tuple(ctx.cache.notes) + tuple(ctx.images.notes)
    _write_tables(out_dir, ctx, prof, results)
    _report_step(ctx, ledger, out_dir, results, prof, notes)
    _write_results(out_dir, results, ledger, notes, t_start)
    if not ledger.errors:
        ctx.cache.remember_run(key, out_dir, results, _OUTPUT_FILES, since=since)
    return RunResult(session=s, out_dir=out_dir, results=results, stages=dict(ledger.stages),
                     response=ctx.response, mapping=ctx.mapping, illumination=prof,
                     points=getattr(ctx.mapping, "posterior", None)
                     if getattr(ctx.mapping, "source", "") == "points" else None,
                     exit_code=1 if ledger.errors else 0,
                     error_line=ledger.errors[0] if ledger.errors else None,
                     timings_s=ledger.timings, notes=notes)


# --------------------------------------------------------------------------- the run's steps

#: the files a run writes beside results.json (what a replayed run rewrites)
_OUTPUT_FILES = ("response.csv", "edges.csv", "points.csv", "board.csv", "illumination.csv",
                 "report.html")


def _replayed(s, out_dir: Path, results: dict, t_start: float) -> RunResult:
    """An unchanged run: the last run's outputs, and results.json with this run's time."""
    ledger = _Ledger(stages=dict(results["stages"]))
    results["session"] = {**results["session"],
                          "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")}
    notes = tuple(results.get("notes") or ())
    _write_results(out_dir, results, ledger, notes, t_start)
    return RunResult(session=s, out_dir=out_dir, results=results, stages=dict(ledger.stages),
                     timings_s=ledger.timings, notes=notes)



@dataclass
class _Ledger:
    """What a run records as it goes: each stage's status and time, the errors in order,
    and the results blocks the stages produced (in the order they ran)."""

    stages: dict[str, str] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)
    blocks: dict[str, Any] = field(default_factory=dict)

    def attempt(self, name: str, fn):
        """Run one stage; a MeasureError becomes its status (``failed: ...``), not a crash."""
        t0 = time.perf_counter()
        try:
            return fn()
        except MeasureError as exc:
            self.stages[name] = _status_of(exc)
            self.errors.append(str(exc))
            return None
        finally:
            self.timings[name] = time.perf_counter() - t0

    def failed(self, stage: str) -> bool:
        return self.stages.get(stage, "").startswith("failed")


def _open(session, out) -> tuple[Any, Path]:
    """The loaded session and its output folder (made; never inside the session)."""
    from measure.session import Session, load_session

    s = session if isinstance(session, Session) else load_session(Path(session))
    out_dir = Path(out) if out is not None else default_out_dir(s)
    if _inside(out_dir, s.root):
        raise MeasureError(f"--out {out_dir}: the output folder must not be inside the session "
                           f"folder {s.root} (sessions are never written)")
    out_dir.mkdir(parents=True, exist_ok=True)
    return s, out_dir


def _ingest_step(ctx, ledger: _Ledger) -> None:
    """Hashes of every file now (cheap); decoding happens lazily inside each stage."""
    s = ctx.session
    for sh in [*s.bracket, *s.mapping, *s.illumination, *getattr(s, "board", ())]:
        ctx.images.sha256(sh.path)
    ledger.stages["ingest"] = "ran"


def _response_step(ctx, ledger: _Ledger):
    status, curve, block = _response_stage(ctx)
    ledger.stages["response"] = status
    ctx.response = curve
    ctx.response_key = ctx.cache.key("response-result", block) if block else ""
    if block is not None:
        ledger.blocks["response"] = block
    return curve


def _needs_failed_response(ledger: _Ledger, shots) -> bool:
    return ledger.failed("response") and any(not is_raw(sh.path) for sh in shots)


def _mapping_step(ctx, ledger: _Ledger):
    if _needs_failed_response(ledger, ctx.session.mapping):
        ledger.stages["mapping"] = "skipped: needs the camera response, which failed"
        return None
    status, outcome = _mapping_stage(ctx)
    ledger.stages["mapping"] = status
    ctx.mapping = outcome
    if outcome is not None:
        ledger.blocks["mapping"] = outcome.block
        if status == "ran":
            ctx.prefetch_figures({"schema": SCHEMA, **ledger.blocks})
    return outcome


def _illumination_step(ctx, ledger: _Ledger):
    try:
        return _illumination_outcome(ctx, ledger)
    finally:              # the wall pictures read ahead and not taken are dropped
        if ctx.walls_ahead is not None:
            ctx.walls_ahead.close()


def _illumination_outcome(ctx, ledger: _Ledger):
    s = ctx.session
    if _needs_failed_response(ledger, s.illumination):
        ledger.stages["illumination"] = "skipped: needs the camera response, which failed"
        return None
    if s.illumination and ledger.failed("mapping"):
        ledger.stages["illumination"] = "skipped: needs the mapping, which failed"
        return None
    status, prof = _illumination_stage(ctx)
    ledger.stages["illumination"] = status
    if prof is not None:
        ledger.blocks["illumination"] = prof.block
    return prof


def _results_document(ctx, ledger: _Ledger) -> dict:
    """results.json in the contract's order: schema, session, stages, the stage blocks."""
    ledger.stages.setdefault("report", "pending")
    return {"schema": SCHEMA, "session": _session_block(ctx.session, ctx),
            "stages": ledger.stages, **ledger.blocks}


def _report_step(ctx, ledger: _Ledger, out_dir: Path, results: dict, prof, notes) -> None:
    """The page, re-rendered only when what it shows changed (timings and dates aside)."""
    def report():
        key = ctx.cache.key("report", dumps_json(_shown(results, ledger.stages)), notes)
        hit, html = ctx.cache.load("report", key)
        if not hit or not isinstance(html, str):
            ctx.warm_figures()
            html = _render_report(ctx, results, prof, ledger.stages, notes)
            ctx.cache.store("report", key, html)
        atomic_write_text(out_dir / "report.html", html)
        ledger.stages["report"] = "cached" if hit else "ran"
    try:
        ledger.attempt("report", report)
    finally:
        if ctx.figure_pool:
            ctx.figure_pool.shutdown(wait=True, cancel_futures=True)


def _shown(results: dict, stages: dict) -> dict:
    """What the page shows: a stage that was cached counts as the run that made it."""
    shown = {k: v for k, v in results.items() if k not in ("timings_s",)}
    shown["session"] = {k: v for k, v in shown["session"].items() if k != "created"}
    shown["stages"] = {k: ("ran" if v == "cached" else v) for k, v in stages.items()
                       if k != "report"}
    return shown


def _write_results(out_dir: Path, results: dict, ledger: _Ledger, notes, t_start: float) -> None:
    results["stages"] = dict(ledger.stages)
    ledger.timings["total"] = time.perf_counter() - t_start
    results["timings_s"] = {k: round(v, 4) for k, v in ledger.timings.items()}
    if notes:
        results["notes"] = list(notes)
    try:
        dumps_json(results)
    except ValueError as exc:  # a stage let a NaN through: refuse to write it
        raise StageError(f"results.json not written: {exc}") from None
    atomic_write_json(out_dir / "results.json", results)


def _inside(path: Path, root: Path) -> bool:
    try:
        path.resolve().relative_to(root.resolve())
        return True
    except ValueError:
        return False


def _session_block(s, ctx) -> dict:
    files = [{"file": sh.file, "kind": sh.kind, "sha256": ctx.images.sha256(sh.path),
              "exposure_s": sh.exposure_s, "rotation_deg": sh.rotation_deg}
             for sh in [*s.bracket, *s.mapping, *s.illumination]]
    return {"name": s.name, "lens": s.lens_model, "camera": s.camera_model,
            "f_number": s.f_number, "pixel_pitch_mm": s.pixel_pitch_mm,
            "camera_kind": s.camera_kind, "protocol": s.protocol.name,
            "pupil_offset_mm": s.pupil_offset_mm, "files": files, **_frame_keys(ctx),
            "measure_version": __version__,
            "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")}


def _frame_keys(ctx) -> dict:
    """``image_width_px``/``image_height_px``: the frame the mapping describes (what an
    export needs without the session folder), where known: from the mapping stage (also
    when it was cached) or from any picture this run decoded."""
    size = getattr(ctx.mapping, "frame_px", None) or ctx.images.frame_size_px
    return {} if size is None else {"image_width_px": int(size[0]),
                                    "image_height_px": int(size[1])}


def _write_tables(out_dir: Path, ctx, prof, results) -> None:
    from measure import response as resp

    if ctx.response is not None:
        resp.write_response_csv(out_dir / "response.csv", ctx.response)
    if ctx.mapping is not None and ctx.mapping.edges is not None:
        atomic_write_csv(out_dir / "edges.csv", ctx.mapping.edges)
    if ctx.mapping is not None and ctx.mapping.source == "points":
        atomic_write_csv(out_dir / "points.csv", ctx.mapping.posterior.table)
    if ctx.mapping is not None and ctx.mapping.source == "board":
        atomic_write_csv(out_dir / "board.csv", ctx.mapping.posterior.table)
    if prof is not None:
        atomic_write_csv(out_dir / "illumination.csv", prof.table_columns)


def _render_report(ctx, results, prof, stages, notes) -> str:
    from measure import report

    ctx.warm.wait("report")
    # a board mapping brings its corners (board.csv) for the board figures
    return report.render_report(results, report.inputs_from_run(
        session=ctx.session, response=ctx.response, mapping=ctx.mapping, illumination=prof,
        images=ctx.images, notes=notes), executor=ctx.figure_pool or None,
        memo=ctx.figure_memo)


# --------------------------------------------------------------------------- summary


def _fmt(e, pct=False, digits=4) -> str:
    if not e:
        return "—"
    k = 100.0 if pct else 1.0
    v, (lo, hi) = e["value"] * k, e["ci95"]
    return f"{v:.{digits}g} [{lo * k:.{digits}g}, {hi * k:.{digits}g}]"


def summary(result: RunResult) -> str:
    """A one-screen summary of a run for the terminal."""
    r = result.results
    lines = [f"measure {__version__} — session {r['session']['name']} → {result.out_dir}", ""]
    lines += [f"  {k:<13} {v}" for k, v in r["stages"].items()]
    m = r.get("mapping")
    if m:
        lines += ["", "  mapping (median [95 % interval])",
                  f"    focal length  {_fmt(m.get('focal_length_mm'))} mm",
                  f"    alpha         {_fmt(m.get('alpha'))}",
                  f"    c             {_fmt(m.get('c_mm'))} mm",
                  "    compression90 "
                  f"{_fmt((m.get('compression_90') or {}).get('square'), True)} %"]
    il = r.get("illumination")
    if il:
        lines += ["", f"  relative illumination (reach {il.get('reach_deg', float('nan')):.1f}°)"]
        for a, e in (il.get("relative") or {}).items():
            lines.append(f"    {a:>5}°  {_fmt(e, True, 3)} %")
    lines += ["", f"  total {result.timings_s.get('total', 0):.2f} s; report: "
              f"{result.out_dir / 'report.html'}"]
    if result.error_line:
        lines.append(f"  error: {result.error_line}")
    return "\n".join(lines)
