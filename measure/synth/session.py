"""A whole synthetic session written to a folder: every frame rendered, captured and written,
``session.toml`` (CONTRACT.md) beside them, and ``truth.json`` with the truth of each image.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from measure.synth.camera import Camera
from measure.synth.common import aperture_gain
from measure.synth.exposure import NOMINAL_SHUTTER_S, capture, true_exposure_s
from measure.synth.lens import Lens
from measure.synth.render import render_linear
from measure.synth.scene import Scene
from measure.synth.truths import edge_truth, truth
from measure.synth.writers import write_dng, write_jpeg, write_tiff16

__all__ = ["make_session"]

_EXTENSIONS = {"dng": ".dng", "jpeg": ".jpg", "tiff16": ".tif", "scan16": ".tif"}
_PREFIX = {"bracket": "b", "mapping": "m", "illumination": "w"}
_EDGE_COLUMNS = ("k", "azimuth_deg", "phi_deg", "theta_deg", "r_px", "s_px", "x_px", "y_px",
                 "polarity")


def make_session(out_dir, *, lens: Lens, camera: Camera, scene: Scene, bracket: bool = True,
                 mapping_pans_deg: Sequence[float] = (0.0,),
                 illumination_pans_deg: Sequence[float] = (-60, -40, -20, 0, 20, 40, 60),
                 seed: int = 0, name: str | None = None,
                 reuse: dict[str, str] | None = None,
                 channels: Sequence[str] = ("red", "green", "blue"),
                 protocol: str = "kumler-bauer-2000") -> Path:
    """Render and write a whole session: images, ``session.toml`` and ``truth.json``.

    Parameters
    ----------
    out_dir : path-like
        The session folder (created).
    lens, camera, scene : Lens, Camera, Scene
    bracket : bool
        Write the 8-frame bracket (1/2 … 1/250 s nominal) of the bracket scene.
    mapping_pans_deg, illumination_pans_deg : sequence of float
        Pans of the checker-tape and gray-wall images (empty: none).
    seed : int
        Seed of noise and flicker (``np.random.default_rng(seed)``).
    name : str, optional
        Session name (default: the folder's name).
    reuse : dict, optional
        [reuse] entries ("response", "mapping") written into the manifest.
    channels : sequence of str
        Channels rendered (green alone writes gray TIFFs / JPEGs).

    Returns
    -------
    Path
        ``out_dir/session.toml``.
    """
    from measure.results import atomic_write_json, atomic_write_text

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    name = name or out.name
    if camera.capture == "dng":
        channels = ("red", "green", "blue")
    shoot = _Shooter(out, lens, camera, scene, channels, np.random.default_rng(seed))
    blocks = _shoot_bracket(shoot) if bracket else []
    blocks += _shoot_pans(shoot, "mapping", mapping_pans_deg)
    blocks += _shoot_pans(shoot, "illumination", illumination_pans_deg)
    text = _manifest_head(name, protocol, lens, camera, scene, reuse) + "\n" + "\n".join(blocks)
    manifest = atomic_write_text(out / "session.toml", text)
    doc = {"schema": "measure.synth.truth/1", "name": name, **truth(lens, camera, scene),
           "images": shoot.records, "seed": seed}
    atomic_write_json(out / "truth.json", doc)
    return manifest


class _Shooter:
    """Renders, captures and writes the frames of one session in order (one noise and
    flicker stream for all of them), keeping each frame's truth record."""

    def __init__(self, out: Path, lens: Lens, camera: Camera, scene: Scene,
                 channels: Sequence[str], rng: np.random.Generator):
        self.out, self.lens, self.camera, self.scene = out, lens, camera, scene
        self.channels, self.rng = channels, rng
        self.ext = _EXTENSIONS[camera.capture]
        self.records: list[dict[str, Any]] = []

    def __call__(self, kind: str, sub: str, idx: int, pan: float, nominal: float) -> str:
        """Shoot frame ``idx`` of folder ``sub`` at ``pan`` degrees and a nominal shutter
        speed; returns its path relative to the session folder."""
        lens, camera, scene, rng = self.lens, self.camera, self.scene, self.rng
        true_s = true_exposure_s(nominal)
        g = 1.0 + (rng.uniform(-scene.flicker, scene.flicker) if scene.flicker > 0 else 0.0)
        lin = render_linear(kind, lens, camera, scene, pan_deg=pan, channels=self.channels)
        codes = capture(lin, camera, exposure_s=true_s, rng=rng, gain=g)
        rel = f"{sub}/{_PREFIX[sub]}{idx:02d}{self.ext}"
        _write_frame(self.out / rel, codes, camera, lens, nominal)
        rec = {"file": rel, "kind": kind, "pan_deg": float(pan), "exposure_nominal_s": nominal,
               "exposure_s": true_s, "flicker_gain": g,
               "centre_x_px": camera.centre_px[0], "centre_y_px": camera.centre_px[1],
               "roll_deg": camera.roll_deg}
        if kind == "mapping":
            et = edge_truth(lens, camera, scene, pan_deg=pan)
            et = et[et["visible"]]
            rec["edges"] = {c: et[c].tolist() for c in _EDGE_COLUMNS}
        self.records.append(rec)
        return rel

    def nominal_for(self, peak: float) -> float:
        """The nominal speed that puts irradiance ``peak`` at about 0.75 of full well."""
        camera = self.camera
        aperture = aperture_gain(self.lens.f_number)
        return _pick_nominal(0.75 * camera.full_well_e / (peak * aperture * camera.sensitivity_e))


def _shoot_bracket(shoot: _Shooter) -> list[str]:
    """The 8-frame bracket (1/2 … 1/250 s nominal) of the bracket scene; its manifest blocks."""
    blocks = []
    for i, nom in enumerate(NOMINAL_SHUTTER_S):
        rel = shoot("bracket", "bracket", i, 0.0, nom)
        blocks.append(f'[[bracket]]\nfile = "{rel}"\nexposure_s = {nom!r}\n')
    return blocks


def _shoot_pans(shoot: _Shooter, section: str, pans_deg: Sequence[float]) -> list[str]:
    """The checker-tape ("mapping") or gray-wall ("illumination") images at ``pans_deg``,
    all at the one shutter speed that exposes the white squares or the wall's brightest
    light; their manifest blocks."""
    scene = shoot.scene
    if section == "mapping":
        kind, t = "mapping", shoot.nominal_for(scene.light_level * scene.white_reflectance)
    else:
        kind, t = "wall", shoot.nominal_for(scene.light_level * scene.wall_reflectance
                                            * (1 + scene.wall_unevenness + scene.glare))
    blocks = []
    for i, pan in enumerate(pans_deg):
        rel = shoot(kind, section, i, pan, t)
        blocks.append(f'[[{section}]]\nfile = "{rel}"\nrotation_deg = {float(pan)!r}\n'
                      f"exposure_s = {t!r}\n")
    return blocks


def _manifest_head(name: str, protocol: str, lens: Lens, camera: Camera, scene: Scene,
                   reuse: dict[str, str] | None) -> str:
    """``session.toml`` up to its image blocks: name, protocol, [camera], [lens], [setup] and
    the optional [reuse]."""
    lines = ["# written by `measure synth` (measure.synth.make_session); truth in truth.json",
             "schema = 1", f"name = {_toml_value(name)}", f"protocol = {_toml_value(protocol)}",
             "", "[camera]", f"model = {_toml_value(camera.model)}",
             f"pixel_pitch_mm = {camera.pixel_pitch_mm!r}", f"kind = {_toml_value(camera.kind)}",
             "", "[lens]", f"model = {_toml_value(lens.name)}", f"f_number = {lens.f_number!r}",
             "", "[setup]"]
    if scene.pupil_in_manifest:   # (left out: the offset is unknown to the pipeline)
        lines += [f"pupil_offset_mm = {float(scene.pupil_offset_mm)!r}"]
    lines += [""]
    if reuse:
        lines += ["[reuse]"] + [f"{k} = {_toml_value(v)}" for k, v in reuse.items()] + [""]
    return "\n".join(lines)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    return json.dumps(str(v))


def _pick_nominal(target_s: float) -> float:
    """The nominal shutter speed (1/2 … 1/4000) nearest to ``target_s`` in stops."""
    speeds = (*NOMINAL_SHUTTER_S, 1 / 500, 1 / 1000, 1 / 2000, 1 / 4000, 1.0, 2.0)
    return min(speeds, key=lambda t: abs(math.log2(t / target_s)))


def _write_frame(path: Path, codes: np.ndarray, camera: Camera, lens: Lens, nominal_s: float):
    if camera.capture == "dng":
        write_dng(path, codes, black_level=camera.black_level, white_level=camera.white_level,
                  exposure_s=nominal_s, f_number=lens.f_number, model=camera.model)
    elif camera.capture == "jpeg":
        write_jpeg(path, codes, exposure_s=nominal_s, f_number=lens.f_number,
                   quality=camera.jpeg_quality, model=camera.model)
    else:
        write_tiff16(path, codes, exposure_s=nominal_s, f_number=lens.f_number)
