"""Relative illumination: the separable wall × lens model fitted to the panned wall pictures.

Public names are re-exported here and imported lazily (on first use), so that importing
the package costs nothing until a step is called; see ``docs/architecture.md``.
"""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submodules=["fit"],
    submod_attrs={
        "fit": [
            "CORE_FIELD_DEG",
            "EXTRA_MARGIN_PX",
            "HORIZON_BAND_DEG",
            "IlluminationProfile",
            "MAX_EXTRAPOLATION_DEG",
            "NONRAW_SYSTEMATIC",
            "STOP_TOLERANCE_DEG",
            "WallMap",
            "camera_theta",
            "fit_illumination",
            "reference_cos4",
            "reference_ftheta",
        ],
    },
)
