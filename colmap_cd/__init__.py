"""colmap_cd: crowd-sourced scene change detection and local map update for COLMAP maps."""

import sys

# OpenCV must be loaded before pycolmap: pycolmap's wheel carries its own zlib, and the system's
# zlib loaded after it binds to that copy, so OpenCV's first PNG aborts the process (free():
# invalid pointer), a pool worker's included, which leaves its pool waiting (colmap/colmap#3477).
if "pycolmap" in sys.modules and "cv2" not in sys.modules:
    raise ImportError("import colmap_cd (or cv2) before pycolmap: with pycolmap imported first, OpenCV "
                      "aborts the process on the first PNG it writes (pycolmap's wheel carries its own zlib)")
import cv2  # noqa: E402, F401

__version__ = "0.1.0"

# The Python API is the submodule colmap_cd.api (``from colmap_cd import api``; docs/api.md): one
# function per command. It is not imported here, so that importing a stage loads no other.
__all__ = ["__version__", "api"]
