"""colmap_cd: crowd-sourced scene change detection and local map update for COLMAP maps."""

# OpenCV must be loaded before pycolmap: pycolmap's wheel carries its own zlib, and writing a
# PNG with OpenCV after pycolmap was imported first aborts the process (free(): invalid pointer).
import cv2  # noqa: F401

__version__ = "0.1.0"

# The Python API is the submodule colmap_cd.api (``from colmap_cd import api``; docs/api.md): one
# function per command. It is not imported here, so that importing a stage loads no other.
__all__ = ["__version__", "api"]
