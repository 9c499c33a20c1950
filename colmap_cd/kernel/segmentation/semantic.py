"""Semantic segmentation backends: ADE20K-150 label maps (uint8, 0-based ids) per image.

Backends, chosen by a spec string:
  ``none``              no semantics: every pixel counts
  ``labels:DIR``        label maps given with the images, ``DIR/<image name>.png`` (the name's
                        extension replaced by .png), the image's size
  ``geometry``          ground and sky from the map's 3D points and the images' poses, no
                        model (geometry.py); needs a workspace (detect, run)
  ``torchscript:PATH``  a TorchScript model: input (B, 3, h, w) float32 RGB in [0, 1], output
                        (B, 150, h', w') ADE20K-150 logits; images are resized so their longer
                        side is ``input_size``, logits are resized back (bilinear) before argmax
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np

from colmap_cd.errors import InputError
from colmap_cd.formats import validate_image_name
from colmap_cd.kernel.segmentation.ade20k import ADE20K_ID

#: Classes whose pixels are never change evidence (the paper: sky, ground, humans, plants...).
DEFAULT_EXCLUDED = ("sky", "tree", "grass", "plant", "flower", "person", "car", "bus", "truck",
                    "van", "bicycle", "minibike", "road", "floor", "sidewalk", "earth", "water")


def excluded_ids(names) -> np.ndarray:
    """ADE20K names -> sorted id array; InputError for an unknown name."""
    unknown = [n for n in names if n not in ADE20K_ID]
    if unknown:
        raise InputError(f"unknown ADE20K class names: {', '.join(unknown)}")
    return np.array(sorted(ADE20K_ID[n] for n in names), np.uint8)


# Classes that stand in front of the surfaces the maps are of: where another image shows one,
# the surface behind it is hidden from that image (the ground and the sky hide nothing).
OCCLUDING_CLASSES = ("tree", "plant", "person", "car", "bus", "truck", "van", "bicycle", "minibike")
OCCLUDING_IDS = excluded_ids(OCCLUDING_CLASSES)


class NoSemantics:
    spec = "none"

    def predict(self, name: str, image: np.ndarray) -> None:
        return None


class LabelMaps:
    """Label maps from a folder. Not cached (``cached``): a label map is read as fast as a
    cached one, and an edited file is read as it is now."""

    cached = False

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise InputError("no such label map folder", path=self.folder)
        self.spec = f"labels:{self.folder.resolve()}"  # one folder, however it was spelt

    def path(self, name: str) -> Path:
        return self.folder / Path(validate_image_name(name, str(self.folder))).with_suffix(".png")

    def digest(self, names) -> str:
        """A content hash of the label maps of the images ``names`` (absent files count as
        absent), so results are redone when a file changes, not when its folder is spelt
        another way or a new batch's files are added beside it."""
        h = hashlib.blake2b(digest_size=16)
        for name in sorted(names):
            path = self.path(name)
            h.update(name.encode() + b"\0")
            h.update(hashlib.blake2b(path.read_bytes(), digest_size=16).digest() if path.is_file() else b"-")
        return h.hexdigest()

    def predict(self, name: str, image: np.ndarray) -> np.ndarray:
        path = self.path(name)
        # Checked first: OpenCV logs its own warning line for a file that is not there.
        labels = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
        if labels is None:
            raise InputError("missing or unreadable label map", path=path)
        if labels.ndim != 2 or labels.dtype != np.uint8:
            raise InputError(f"label maps must be single-channel uint8, got {labels.dtype} {labels.shape}", path=path)
        if labels.shape != image.shape[:2]:
            raise InputError(f"label map is {labels.shape[1]}x{labels.shape[0]}, the image "
                             f"{image.shape[1]}x{image.shape[0]}", path=path)
        return labels


class TorchScriptSemantics:
    """A user-supplied TorchScript model returning ADE20K-150 logits, run on the CPU."""

    def __init__(self, path: Path, input_size: int = 512):
        from colmap_cd.kernel.torchscript import load_torchscript, model_spec
        self.path = Path(path)
        self.model = load_torchscript(self.path)
        self.input_size = input_size
        self.spec = model_spec(self.path)

    def __reduce__(self):
        # A TorchScript module does not pickle: a dask worker loads the file itself.
        return type(self), (self.path, self.input_size)

    def predict(self, name: str, image: np.ndarray) -> np.ndarray:
        return self.predict_batch([image])[0]

    def predict_batch(self, images: list[np.ndarray]) -> list[np.ndarray]:
        """(h, w) uint8 label maps of BGR images; images of one size share a forward pass."""
        import torch

        from colmap_cd.kernel.torchscript import forward_by_size
        out = [None] * len(images)
        for group, logits, (h, w) in forward_by_size(self.model, images, self.input_size):
            if logits.ndim != 4 or logits.shape[:2] != (len(group), 150):
                raise InputError(f"expected ({len(group)}, 150, h, w) logits, got {tuple(logits.shape)}",
                                 path=self.path)
            logits = torch.nn.functional.interpolate(logits, size=(h, w), mode="bilinear", align_corners=False)
            for i, labels in zip(group, logits.argmax(1).to(torch.uint8).numpy()):
                out[i] = labels
        return out


def semantic_backend(spec: str, geometry=None):
    """The backend of a spec; ``geometry``: for ``geometry``, the backend the caller built from a
    workspace's map and query poses (``stages.geometry_semantics``)."""
    if spec == "none":
        return NoSemantics()
    if spec == "geometry":
        if geometry is None:
            raise InputError("--semantics geometry needs a workspace's map and query poses (detect, run)")
        return geometry
    kind, _, arg = spec.partition(":")
    if kind == "labels" and arg:
        return LabelMaps(Path(arg))
    if kind == "torchscript" and arg:
        return TorchScriptSemantics(Path(arg))
    raise InputError(f"unknown semantic backend {spec!r} (none, geometry, labels:DIR or torchscript:PATH)")
