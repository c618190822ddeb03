"""The physically based renderer of whole sessions with their analytic truth (``measure synth``).

One module per part of the physics, in the order light takes: ``lens`` (mapping, stop,
falloff, lateral colour; the paper's lenses), ``camera`` (sensor, pose, the fisheye model),
``scene`` (table, checker tape, room, wall, bracket target: radiance along world rays),
``coverage`` (analytic anti-aliasing of hard boundaries), ``psf`` (the blur on the pixel
grid), ``render`` (irradiance of a frame), ``exposure`` (electrons, noise, codes; the true
response and shutter times), ``writers`` (DNG, JPEG, TIFF), ``truths`` (the analytic
truth), ``session`` (a whole session folder) and ``cli`` (``measure synth``); ``common``
holds DEG and SynthError. No submodule shares a name with a function (``capture``,
``truth``): importing a submodule sets the package attribute of its name.

Public names are re-exported here and imported lazily (on first use), so that importing
the package costs nothing until a step is called; see ``docs/architecture.md``.
"""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submodules=["camera", "cli", "common", "coverage", "exposure", "lens", "psf", "render",
                "scene", "session", "truths", "writers"],
    submod_attrs={
        "camera": ["Camera", "D1_CAMERA", "FILM_SCAN_CAMERA", "camera_model"],
        "exposure": ["NOMINAL_SHUTTER_S", "capture", "response_curve_truth", "true_exposure_s"],
        "cli": ["configure_parser", "run_from_args"],
        "common": ["DEG", "SynthError"],
        "lens": ["Lens", "PAPER_LENSES", "compression_square", "paper_lens"],
        "render": ["render_linear"],
        "scene": ["Scene", "rig_errors"],
        "session": ["make_session"],
        "truths": ["edge_truth", "reach_deg", "truth"],
        "writers": ["write_dng", "write_jpeg", "write_tiff16"],
    },
)
