"""Report: the self-contained HTML lab report, its figures, and the paper's tables.

Public names are re-exported here and imported lazily (on first use), so that importing
the package costs nothing until a step is called; see ``docs/architecture.md``.
"""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submodules=["checks", "example", "figures", "inputs", "markup", "page", "pool", "sections",
                "tables"],
    submod_attrs={
        "page": ["prefetch_figures", "render_report"],
        "inputs": [
            "FileRecord",
            "IlluminationInputs",
            "MappingInputs",
            "PointsInputs",
            "ReportImage",
            "ReportInputs",
            "ResponseInputs",
            "SessionInfo",
            "collect_versions",
            "inputs_from_run",
            "thumbnail",
        ],
        "checks": ["ASYMMETRY_LIMIT", "BENIGN_SKIPS", "report_warnings"],
        "sections": ["MAX_CORNER_PARAMS"],
        "example": ["example_report"],
        "pool": ["figure_pool", "warm_worker"],
        "figures": [
            "CHANNEL_COLORS",
            "corner_figure",
            "cos4_reference",
            "departure_figure",
            "draw_numbered",
            "edges_image_figure",
            "ftheta_reference",
            "illumination_figure",
            "lateral_color_figure",
            "mapping_figure",
            "points_figure",
            "ready",
            "response_figure",
            "to_svg",
            "trace_figure",
            "wall_figure",
        ],
        "tables": [
            "CAPTION_41",
            "CAPTION_42",
            "Cell",
            "DASH",
            "NEAR_DEG",
            "PAPER_TABLES",
            "PAPER_TOLERANCES",
            "PaperRow41",
            "PaperRow42",
            "Row41",
            "Row42",
            "TableError",
            "Tables",
            "build_tables",
            "compare_with_paper",
            "configure_parser",
            "format_tables",
            "main",
            "match_paper_lens",
            "rows_from_results",
            "run_from_args",
        ],
    },
)
