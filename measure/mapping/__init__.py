"""Radial mapping: image geometry, sub-pixel tape edges, the mapping posterior, star points.

Public names are re-exported here and imported lazily (on first use), so that importing
the package costs nothing until a step is called; see ``docs/architecture.md``.
"""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submodules=["edges", "forward", "geometry", "indexing", "lateral", "likelihood", "points",
                "posterior", "sampler", "start", "starfield", "summary"],
    submod_attrs={
        "geometry": [
            "ImageGeometry",
            "find_geometry",
            "find_image_circle",
            "line_frame_coords",
            "plane_arrays",
            "resample_line_frame",
        ],
        "edges": ["EdgeSet", "find_edges", "step_model"],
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
