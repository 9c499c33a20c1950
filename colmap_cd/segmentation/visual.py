"""Visual segmentation backends: fine, visually coherent regions (int32 segment ids, H x W).

  ``felzenszwalb``       scikit-image's graph-based superpixels (default)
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

from ..errors import InputError


@dataclass
class SuperpixelOptions:
    # Coarse regions: on the sample street scale 400 / min size 400 gave map-side F1 0.587
    # against 0.535 at 200 / 200 and 0.467 at 100 / 100 (benchmarks/detect_sample.py).
    felzenszwalb_scale: float = 400.0
    felzenszwalb_sigma: float = 0.8
    felzenszwalb_min_size: int = 400
    # Segment an image this many times smaller (sigma and min size scaled along), labels resized
    # back: 0.06 s instead of 0.33 s per 640 x 480 image, but coarser boundaries. On the hard
    # sample's seed 0 map F1 fell from 0.797 to 0.760 at 2 (scale 800; 0.742 at 400), so it is off.
    felzenszwalb_downscale: int = 1
    slic_segments: int = 300
    slic_compactness: float = 10.0

    def __post_init__(self):
        if int(self.felzenszwalb_downscale) != self.felzenszwalb_downscale or self.felzenszwalb_downscale < 1:
            raise InputError(f"felzenszwalb_downscale must be a whole number >= 1, got {self.felzenszwalb_downscale}")


class NoSegments:
    spec = "none"

    def predict(self, image: np.ndarray) -> None:
        return None


class Superpixels:
    def __init__(self, method: str, options: SuperpixelOptions):
        self.method, self.options = method, options
        o = options
        params = (f"{o.felzenszwalb_scale:g},{o.felzenszwalb_sigma:g},{o.felzenszwalb_min_size}"
                  if method == "felzenszwalb" else f"{o.slic_segments},{o.slic_compactness:g}")
        if method == "felzenszwalb" and o.felzenszwalb_downscale > 1:
            params += f",/{o.felzenszwalb_downscale}"
        self.spec = f"{method}:{params}"

    def predict(self, image: np.ndarray) -> np.ndarray:
        from skimage.segmentation import felzenszwalb, slic
        rgb = image[..., ::-1]
        o = self.options
        if self.method == "felzenszwalb":
            d = o.felzenszwalb_downscale
            if d > 1:
                h, w = rgb.shape[:2]
                small = cv2.resize(rgb, (max(1, w // d), max(1, h // d)), interpolation=cv2.INTER_AREA)
                seg = felzenszwalb(small, scale=o.felzenszwalb_scale, sigma=o.felzenszwalb_sigma / d,
                                   min_size=max(1, o.felzenszwalb_min_size // (d * d)))
                seg = cv2.resize(seg.astype(np.int32), (w, h), interpolation=cv2.INTER_NEAREST)
            else:
                seg = felzenszwalb(rgb, scale=o.felzenszwalb_scale, sigma=o.felzenszwalb_sigma,
                                   min_size=o.felzenszwalb_min_size)
        else:
            seg = slic(rgb, n_segments=o.slic_segments, compactness=o.slic_compactness, start_label=0)
        return seg.astype(np.int32)


class TorchScriptSegments:
    def __init__(self, path: Path, input_size: int = 512):
        from ..torchscript import load_torchscript, model_spec
        self.path = Path(path)
        self.model = load_torchscript(self.path)
        self.input_size = input_size
        self.spec = model_spec(self.path)

    def predict(self, image: np.ndarray) -> np.ndarray:
        return self.predict_batch([image])[0]

    def predict_batch(self, images: list[np.ndarray]) -> list[np.ndarray]:
        """(h, w) int32 segment ids of BGR images; images of one size share a forward pass."""
        import torch

        from ..torchscript import forward_by_size
        out = [None] * len(images)
        for group, seg, (h, w) in forward_by_size(self.model, images, self.input_size):
            if seg.ndim == 4:
                seg = seg.argmax(1)
            if seg.ndim != 3 or seg.shape[0] != len(group):
                raise InputError(f"{self.path}: expected ({len(group)}, h, w) segment ids or ({len(group)}, K, h, w) "
                                 f"scores, got {tuple(seg.shape)}")
            for i, ids in zip(group, seg.to(torch.int32).numpy()):
                out[i] = cv2.resize(ids, (w, h), interpolation=cv2.INTER_NEAREST)
        return out


def segment_backend(spec: str, options: SuperpixelOptions | None = None):
    options = options or SuperpixelOptions()
    if spec == "none":
        return NoSegments()
    if spec in ("felzenszwalb", "slic"):
        return Superpixels(spec, options)
    kind, _, arg = spec.partition(":")
    if kind == "torchscript" and arg:
        return TorchScriptSegments(Path(arg))
    raise InputError(f"unknown segmentation backend {spec!r} (felzenszwalb, slic, none or torchscript:PATH)")
