"""Loading user-supplied TorchScript models (the learned backends), CPU only.

torch is an optional dependency (``pip install colmap_cd[deep]``); only TorchScript archives are
loaded (``torch.jit.load``), never pickles.
"""

from __future__ import annotations

import hashlib
import warnings
from pathlib import Path

import cv2
import numpy as np

from colmap_cd.errors import InputError


def load_torchscript(path: Path):
    path = Path(path)
    if not path.is_file():
        raise InputError("no such TorchScript model", path=path)
    try:
        import torch
    except ImportError:
        raise InputError("TorchScript backends need torch: pip install 'colmap_cd[deep]'") from None
    try:
        with warnings.catch_warnings():  # torch 2.13 marks jit.load deprecated; it is what loads TorchScript
            warnings.simplefilter("ignore", DeprecationWarning)
            model = torch.jit.load(str(path), map_location="cpu")
    except Exception as e:  # torch raises RuntimeError/ValueError with long messages
        raise InputError(f"not a TorchScript model ({str(e).strip().splitlines()[0]})", path=path) from None
    model.eval()
    return model


def model_spec(path: Path) -> str:
    """The identity of a model file, by content: caches and recorded runs use it, so new
    weights at the same path are never mistaken for the old ones."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return f"torchscript:sha256={digest.hexdigest()[:16]}"


def to_input(image_bgr: np.ndarray, input_size: int):
    """BGR uint8 (H, W, 3) -> float32 RGB tensor (1, 3, h, w) in [0, 1], longer side input_size."""
    import torch
    h, w = image_bgr.shape[:2]
    scale = input_size / max(h, w)
    resized = cv2.resize(image_bgr, (max(1, round(w * scale)), max(1, round(h * scale))),
                         interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    rgb = resized[..., ::-1].astype(np.float32) / 255.0
    return torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1)))[None]


def forward_by_size(model, images_bgr: list[np.ndarray], input_size: int):
    """Run the model once per group of same-size images (one forward pass each); yields
    (indices into images_bgr, the model's output, (h, w) of those images)."""
    import torch
    groups: dict[tuple, list[int]] = {}
    for i, image in enumerate(images_bgr):
        groups.setdefault(image.shape[:2], []).append(i)
    for (h, w), group in groups.items():
        batch = torch.cat([to_input(images_bgr[i], input_size) for i in group])
        with torch.inference_mode():
            yield group, model(batch), (h, w)
