"""Camera response ("gamma") curves from brackets: a registry of published methods.

Public names are re-exported here and imported lazily (on first use), so that importing
the package costs nothing until a step is called; see ``docs/architecture.md``.
"""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submodules=["align", "bracket", "debevec1997", "gauge", "robertson2003", "samples", "solve",
                "synthetic", "timing"],
    submod_attrs={
        "solve": [
            "DEFAULT",
            "DEFAULT_METHOD",
            "LinearityCheck",
            "METHODS",
            "PLAUSIBLE_DEVIATION",
            "ResidualProfile",
            "ResponseCurve",
            "check_linearity",
            "pair_consistency",
            "read_response_csv",
            "solve_response",
            "standard_series_s",
            "validate_method",
            "write_response_csv",
        ],
        "align": ["align_frames", "frame_shifts"],
        "bracket": ["check_inputs", "check_order", "usable_frames"],
        "samples": ["candidate_codes", "fit_sample", "stratify", "timing_sample"],
        "gauge": ["choose_series", "settle_times"],
        "timing": ["time_from_neighbour", "time_the_rest"],
    },
)
