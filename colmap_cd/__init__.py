"""colmap_cd: crowd-sourced scene change detection and local map update for COLMAP maps."""

# OpenCV must be loaded before pycolmap: pycolmap's wheel carries its own zlib, and writing a
# PNG with OpenCV after pycolmap was imported first aborts the process (free(): invalid pointer).
import cv2  # noqa: F401

__version__ = "0.1.0"
