"""Camera response ("gamma") curves from brackets: a registry of published methods.

Public names are re-exported here and imported lazily (on first use), so that importing
the package costs nothing until a step is called; see ``docs/architecture.md``.
"""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submodules=["align", "debevec1997", "robertson2003", "solve", "synthetic"],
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
    },
)
