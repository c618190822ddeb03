"""Ingest: decode raw (LibRaw), TIFF, JPEG and PNG captures into linear or code planes, with EXIF.

Public names are re-exported here and imported lazily (on first use), so that importing
the package costs nothing until a step is called; see ``docs/architecture.md``.
"""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submodules=["decode"],
    submod_attrs={
        "decode": [
            "CHANNELS",
            "EXPOSURE_DISAGREEMENT",
            "Image",
            "PLANE_CHANNELS",
            "Plane",
            "RAW_EXTENSIONS",
            "check_same_size",
            "read_exif",
            "read_image",
        ],
    },
)
