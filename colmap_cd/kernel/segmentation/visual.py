"""Visual segmentation backends: fine, visually coherent regions (int32 segment ids, H x W).

  ``felzenszwalb``       Felzenszwalb-Huttenlocher graph-based superpixels (default): scikit-image's
                         algorithm and segments, compiled by numba (segmentation/felzenszwalb.py)
  ``felzenszwalb-opencv`` OpenCV's implementation of the same (contrib's ximgproc)
  ``slic``               scikit-image's SLIC superpixels
  ``torchscript:PATH``   a TorchScript model: input (B, 3, h, w) float32 RGB in [0, 1], output
                         (B, h', w') integer segment ids or (B, K, h', w') scores (argmax);
                         resized back with nearest neighbours; same-size images are batched
  ``none``               no segments: changes are drawn as disks around changed keypoints
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from colmap_cd.errors import InputError
from colmap_cd.options import option


@dataclass
class SuperpixelOptions:
    # Coarse regions (benchmarks/README.md, detect_sample.py).
    felzenszwalb_scale: float = option(400.0, "Felzenszwalb's scale: larger, coarser segments")
    felzenszwalb_sigma: float = option(0.8, "Felzenszwalb's smoothing before segmenting", unit="px")
    felzenszwalb_min_size: int = option(400, "Felzenszwalb's smallest segment", unit="px")
    slic_segments: int = option(300, "SLIC's number of segments")
    slic_compactness: float = option(10.0, "SLIC's compactness")


class NoSegments:
    spec = "none"

    def predict(self, image: np.ndarray) -> None:
        return None


def _opencv_graph_segmentation():
    """OpenCV's Felzenszwalb-Huttenlocher graph segmentation (contrib's ximgproc), or None when
    the installed OpenCV has no contrib modules (another package installed opencv-python over
    opencv-contrib-python-headless)."""
    ximgproc = getattr(cv2, "ximgproc", None)
    return getattr(getattr(ximgproc, "segmentation", None), "createGraphSegmentation", None)


class Superpixels:
    """Felzenszwalb-Huttenlocher graph segmentation (scikit-image's algorithm compiled by numba,
    or OpenCV's) or SLIC (scikit-image's).

    ``felzenszwalb`` gives scikit-image's segments several times faster; OpenCV's
    (``felzenszwalb-opencv``, C++) differs in rounding and ties, not in kind (times and F1 of
    each: benchmarks/README.md, ``bench_felzenszwalb.py`` and "The hard preset").
    """

    def __init__(self, method: str, options: SuperpixelOptions):
        self.method, self.options = method, options
        o = options
        if method == "felzenszwalb-opencv":
            self.graph_segmentation = _opencv_graph_segmentation()
            if self.graph_segmentation is None:
                raise InputError("--segments felzenszwalb-opencv: this OpenCV has no contrib modules (cv2.ximgproc); "
                                 "pip install opencv-contrib-python-headless, or use --segments felzenszwalb")
        if method.startswith("felzenszwalb"):
            self.spec = f"{method}:{o.felzenszwalb_scale:g},{o.felzenszwalb_sigma:g},{o.felzenszwalb_min_size}"
        else:
            self.spec = f"{method}:{o.slic_segments},{o.slic_compactness:g}"

    def predict(self, image: np.ndarray) -> np.ndarray:
        """(h, w) int32 segment ids of a BGR image."""
        from colmap_cd.kernel.segmentation.felzenszwalb import felzenszwalb
        o = self.options
        if self.method == "felzenszwalb-opencv":
            segmenter = self.graph_segmentation(o.felzenszwalb_sigma, o.felzenszwalb_scale, o.felzenszwalb_min_size)
            return segmenter.processImage(np.ascontiguousarray(image)).astype(np.int32)
        rgb = image[..., ::-1]
        if self.method == "felzenszwalb":
            return felzenszwalb(rgb, o.felzenszwalb_scale, o.felzenszwalb_sigma, o.felzenszwalb_min_size)
        from skimage.segmentation import slic
        return slic(rgb, n_segments=o.slic_segments, compactness=o.slic_compactness, start_label=0).astype(np.int32)


def segmentations_at(image: np.ndarray, scales: tuple, sigma: float) -> tuple:
    """(h, w) int32 Felzenszwalb segments of a BGR image at each scale (DetectOptions.segment_scales),
    its smallest segment as many pixels as the scale."""
    from colmap_cd.kernel.segmentation.felzenszwalb import felzenszwalb
    rgb = image[..., ::-1] if image.ndim == 3 else image
    return tuple(felzenszwalb(rgb, scale, sigma, int(scale)) for scale in scales)


class TorchScriptSegments:
    def __init__(self, path: Path, input_size: int = 512):
        from colmap_cd.kernel.torchscript import load_torchscript, model_spec
        self.path = Path(path)
        self.model = load_torchscript(self.path)
        self.input_size = input_size
        self.spec = model_spec(self.path)

    def __reduce__(self):
        # A TorchScript module does not pickle: a dask worker loads the file itself.
        return type(self), (self.path, self.input_size)

    def predict(self, image: np.ndarray) -> np.ndarray:
        return self.predict_batch([image])[0]

    def predict_batch(self, images: list[np.ndarray]) -> list[np.ndarray]:
        """(h, w) int32 segment ids of BGR images; images of one size share a forward pass."""
        import torch

        from colmap_cd.kernel.torchscript import forward_by_size
        out = [None] * len(images)
        for group, seg, (h, w) in forward_by_size(self.model, images, self.input_size):
            if seg.ndim == 4:
                seg = seg.argmax(1)
            if seg.ndim != 3 or seg.shape[0] != len(group):
                raise InputError(f"expected ({len(group)}, h, w) segment ids or ({len(group)}, K, h, w) "
                                 f"scores, got {tuple(seg.shape)}", path=self.path)
            for i, ids in zip(group, seg.to(torch.int32).numpy()):
                out[i] = cv2.resize(ids, (w, h), interpolation=cv2.INTER_NEAREST)
        return out


def segment_backend(spec: str, options: SuperpixelOptions | None = None):
    options = options or SuperpixelOptions()
    if spec == "none":
        return NoSegments()
    if spec in ("felzenszwalb", "felzenszwalb-opencv", "slic"):
        return Superpixels(spec, options)
    kind, _, arg = spec.partition(":")
    if kind == "torchscript" and arg:
        return TorchScriptSegments(Path(arg))
    raise InputError(f"unknown segmentation backend {spec!r} (felzenszwalb, felzenszwalb-opencv, slic, none or "
                     "torchscript:PATH)")
