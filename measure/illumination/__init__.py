"""Relative illumination: the separable wall × lens model fitted to the panned wall pictures.

The steps, one module each: ``binning`` (the pictures into binned samples, one at a
time), ``design`` (the log-linear model's basis), ``solve`` (normal equations, Cholesky,
Cauchy IRLS), ``intervals`` (the cluster-robust covariance and the systematic terms),
``profile`` (the result and the continuation to the field stop); ``fit`` runs them.

Public names are re-exported here and imported lazily (on first use), so that importing
the package costs nothing until a step is called; see ``docs/architecture.md``.
"""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submodules=["binning", "design", "fit", "intervals", "profile", "solve"],
    submod_attrs={
        "binning": ["EXTRA_MARGIN_PX", "Samples", "bin_pictures", "camera_theta"],
        "design": ["Design", "bspline_rows", "make_design"],
        "fit": ["HORIZON_BAND_DEG", "fit_illumination"],
        "intervals": ["robust_variance"],
        "profile": [
            "CORE_FIELD_DEG",
            "MAX_EXTRAPOLATION_DEG",
            "NONRAW_SYSTEMATIC",
            "STOP_TOLERANCE_DEG",
            "IlluminationProfile",
            "WallMap",
            "reference_cos4",
            "reference_ftheta",
        ],
        "solve": ["irls"],
    },
)
