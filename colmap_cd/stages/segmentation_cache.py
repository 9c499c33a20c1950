"""Per-image segmentations cached on disk, and the batched backends run into the cache before the
pair workers start (``detect``)."""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from colmap_cd.colmap.workspace import ImageReader, Workspace
from colmap_cd.db.store import Store
from colmap_cd.errors import InputError
from colmap_cd.kernel.working_size import resized, working_size_of


class SegmentationCache:
    """Per-image segmentations under WS/cd_cache/<kind>/<backend key>/<image_id>.png, so an
    image met in many pairs is segmented once."""

    def __init__(self, root: Path, kind: str, spec: str):
        key = hashlib.sha1(spec.encode()).hexdigest()[:12]
        self.folder = Path(root) / "cd_cache" / kind / key
        self.spec = spec

    def _path(self, image_id: int) -> Path:
        return self.folder / f"{image_id}.png"

    def has(self, image_id: int) -> bool:
        return self._path(image_id).is_file()

    def get(self, image_id: int, compute):
        """The cached segmentation, or compute() stored and returned (None is not stored)."""
        path = self._path(image_id)
        cached = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
        if cached is not None:
            return cached.astype(np.int32) if cached.dtype == np.uint16 else cached
        value = compute()
        return None if value is None else self.put(image_id, value)

    def put(self, image_id: int, value: np.ndarray) -> np.ndarray:
        """Store a uint8 label map or integer segment ids (renumbered 0.. when they exceed
        16 bits) atomically; returns what a later get() reads back."""
        if value.dtype != np.uint8:
            if value.min() < 0 or value.max() > 65535:
                value = np.unique(value, return_inverse=True)[1].reshape(value.shape)
            if value.max() > 65535:
                raise InputError(f"more than 65,536 segments in image {image_id}", path=self.spec)
        ok, png = cv2.imencode(".png", value if value.dtype == np.uint8 else value.astype(np.uint16))
        if not ok:
            raise RuntimeError(f"{self.spec}: image {image_id}'s segmentation could not be encoded as PNG")
        self.folder.mkdir(parents=True, exist_ok=True)
        # A temporary file of its own: processes and a dask worker's threads may store one image at once.
        fd, name = tempfile.mkstemp(dir=self.folder, prefix=f"{image_id}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(png.tobytes())
            os.replace(name, self._path(image_id))
        except BaseException:  # a full disk: the error names the file, and nothing is left behind
            Path(name).unlink(missing_ok=True)
            raise
        return value if value.dtype == np.uint8 else value.astype(np.int32)


def segment_cache(root: Path, backend, working_size: int) -> SegmentationCache:
    """The cache of a visual segments backend: segments are computed on the working image
    (working_size.py), so the working size is part of the key; semantic label maps are the photo's."""
    return SegmentationCache(root, "segments", f"{backend.spec}@{working_size}")


def precompute_batched(ws: Workspace, store: Store, backends: dict, image_ids, batch_size: int,
                       progress: bool = True, working_size: int = 0) -> int:
    """Fill the caches of the backends that run in batches (the TorchScript ones) for image_ids,
    ``batch_size`` images per forward pass. backends: {cache kind: backend}: "semantics" run on
    the photos, "segments" on the working images. Run in the main process before the pair
    workers start, so they only read the cache. Returns images run."""
    reader = ImageReader(ws, store)
    done = 0
    for kind, backend in backends.items():
        if not hasattr(backend, "predict_batch"):
            continue
        if kind == "segments":
            cache = segment_cache(ws.root, backend, working_size)
            def read(image_id):
                image = reader.read(image_id)[0]
                return resized(image, working_size_of((image.shape[1], image.shape[0]), working_size))
        else:
            cache = SegmentationCache(ws.root, kind, backend.spec)
            def read(image_id):
                return reader.read(image_id)[0]
        missing = [i for i in image_ids if not cache.has(i)]
        with tqdm(total=len(missing), desc=f"{kind} ({backend.spec})", unit="image", disable=not progress) as bar:
            for start in range(0, len(missing), batch_size):
                ids = missing[start:start + batch_size]
                for image_id, value in zip(ids, backend.predict_batch([read(i) for i in ids])):
                    cache.put(image_id, value)
                bar.update(len(ids))
        done += len(missing)
    return done
