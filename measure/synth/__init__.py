"""The physically based renderer of whole sessions with their analytic truth (``measure synth``).

Public names are re-exported here and imported lazily (on first use), so that importing
the package costs nothing until a step is called; see ``docs/architecture.md``.
"""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submodules=["render"],
    submod_attrs={
        "render": [
            "Camera",
            "D1_CAMERA",
            "DEG",
            "FILM_SCAN_CAMERA",
            "Lens",
            "NOMINAL_SHUTTER_S",
            "PAPER_LENSES",
            "Scene",
            "SynthError",
            "camera_model",
            "capture",
            "compression_square",
            "configure_parser",
            "edge_truth",
            "make_session",
            "paper_lens",
            "reach_deg",
            "render_linear",
            "response_curve_truth",
            "run_from_args",
            "true_exposure_s",
            "truth",
            "write_dng",
            "write_jpeg",
            "write_tiff16",
        ],
    },
)
