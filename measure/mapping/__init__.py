"""Radial mapping: image geometry, sub-pixel tape edges, the mapping posterior, star points.

Public names are re-exported here and imported lazily (on first use), so that importing
the package costs nothing until a step is called; see ``docs/architecture.md``.
"""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submodules=["circle", "edges", "forward", "geometry", "indexing", "lateral", "likelihood",
                "planes", "points", "posterior", "sampler", "start", "starfield", "stepfit",
                "summary", "tapeline"],
    submod_attrs={
        "geometry": [
            "ImageGeometry",
            "find_geometry",
            "find_image_circle",
            "line_frame_coords",
            "plane_arrays",
            "resample_line_frame",
            "block_image",
            "coarse_tape_line",
        ],
        "circle": ["fit_circle", "refine_rim", "rim_level", "rim_points", "coarse_circle"],
        "tapeline": ["LineBounds", "MidLine", "coarse_line", "refine_line", "line_range",
                     "band_edges", "band_chunks", "fit_midline", "strip_energy"],
        "planes": ["block_mean"],
        "stepfit": ["StepFit", "fit_steps", "model_and_jacobian", "step_terms"],
        "edges": ["EdgeSet", "Windows", "detect_transitions", "edge_windows", "find_edges",
                  "fit_fixed", "fit_free", "gather_windows", "k_hints", "screen_edges",
                  "step_model"],
        "posterior": [
            "ALPHA_BOUNDS",
            "CENTRE_PRIOR_PX",
            "IMAGE_SYSTEMATIC",
            "LOG_NOISE_PRIOR_SD",
            "MATCH_TOLERANCE_SQUARES",
            "MAX_RMS_SQUARES",
            "MIN_TAU_MULTIPLE",
            "MappingPosterior",
            "OUTLIER_FRACTION",
            "OUTLIER_WIDTH_SQUARES",
            "RigPriors",
            "SyntheticEdgeSet",
            "edge_positions_px",
            "fit_mapping",
            "index_edges",
            "lateral_color",
            "signed_theta",
            "synthetic_edge_sets",
        ],
        "points": [
            "EquidistantFit",
            "MIN_POINTS",
            "PARAM_NAMES",
            "PointsPosterior",
            "camera_coordinates",
            "fit_equidistant_reference",
            "fit_points",
            "point_directions",
            "project_directions",
            "read_points_csv",
            "rotation_world_to_camera",
        ],
        "starfield": ["star_field"],
    },
)
