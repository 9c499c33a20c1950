"""Global image descriptors for change propagation (the ``describe`` stage) and retrieval.

Backends, chosen by a spec string:
  ``vlad``              VLAD over the image's own COLMAP SIFT descriptors (RootSIFT), with a
                        k-means codebook and PCA-whitening trained on the map; no weights needed
  ``torchscript:PATH``  a user-exported network (NetVLAD-like): input (B, 3, h, w) float32 RGB
                        in [0, 1] with the longer side ``input_size``, output (B, D) descriptors

Every descriptor is L2-normalised, so the similarity of two images is their dot product
(a correlation in [-1, 1]). What a backend learns from the map (VLAD's codebook and PCA) is
stored in cd_retrieval_models under the backend's identity, so later images (queries to
localise) are described in the same space.

VLAD (Jégou et al. 2010, with "All about VLAD"'s intra-normalisation): each RootSIFT
descriptor is assigned to its nearest of k centres; the residuals to the centre are summed
per centre; each centre's sum is L2-normalised (intra-normalisation), the whole vector is
power-normalised (signed square root) and L2-normalised. PCA-whitening trained on the map's
VLADs then decorrelates the dimensions (bursty, frequent visual words stop dominating) and
keeps ``pca_dim`` of them, at most one per ``images_per_dim`` training images: whitening
estimated from fewer samples per dimension turns the training images, which are the images
it then describes, into nearly orthogonal vectors (on the 48-image sample street, keeping 47
dimensions gave co-visible map images a median similarity of -0.014, the same as unrelated
ones; 8 dimensions gave 0.63 against -0.12).
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
from tqdm import tqdm

from colmap_cd.colmap.workspace import ImageReader, Workspace
from colmap_cd.db.store import Store, utc_now
from colmap_cd.errors import InputError
from colmap_cd.options import StageOptions, option, resolved_spec
from colmap_cd.stages.executors import WorkerState
from colmap_cd.stages.stage import require_stage, run_stage


@dataclass
class DescribeOptions(StageOptions):
    backend: str = option("vlad", "global descriptor: vlad (over the map's own SIFT, trained on the map) or "
                          "torchscript:PATH", flag="--global", metavar="BACKEND")
    clusters: int = option(64, "VLAD codebook size")
    training_descriptors: int = option(100_000, "SIFT descriptors sampled from the map for the codebook's k-means")
    training_images: int = option(2000, "map images sampled to train the PCA-whitening")
    pca_dim: int = option(256, "VLAD dimensions kept by the PCA-whitening (at most the map images - 1)")
    images_per_dim: int = option(6, "training images per kept PCA dimension, at least")
    # A small share of the mean eigenvalue is added first so that near-zero components of a
    # small training set are not blown up.
    whitening_power: float = option(0.5, "whitening divides each component by its eigenvalue to this power "
                                    "(0.5: full whitening)")
    whitening_shrinkage: float = option(0.1, "share of the mean eigenvalue added to each before whitening")
    seed: int = option(0, "random seed of the codebook and the sampling")
    input_size: int = option(640, "TorchScript input: longer side", unit="px")
    batch_size: int = option(8, "images per TorchScript forward pass", runtime=True)

    def check(self):
        self.backend = resolved_spec(self.backend)
        if not (self.backend == "vlad" or (self.backend.startswith("torchscript:") and len(self.backend) > 12)):
            raise InputError(f"--global must be vlad or torchscript:PATH, got {self.backend!r}")
        self.require("clusters", self.clusters >= 2, "must be at least 2")
        self.require("training_descriptors", self.training_descriptors >= self.clusters,
                     "must be at least the number of clusters")
        self.require("training_images", self.training_images >= 2, "must be at least 2")
        self.require("pca_dim", self.pca_dim >= 1, "must be at least 1")
        self.require("images_per_dim", self.images_per_dim >= 1, "must be at least 1")
        self.require("whitening_power", 0 <= self.whitening_power <= 1, "must be in [0, 1]")
        self.require("whitening_shrinkage", self.whitening_shrinkage >= 0, "must be at least 0")
        self.require("input_size", self.input_size >= 16, "must be at least 16")
        self.require("batch_size", self.batch_size >= 1, "must be at least 1")


# --- VLAD ----------------------------------------------------------------------------------------

def rootsift(descriptors: np.ndarray) -> np.ndarray:
    """(N, 128) uint8 SIFT -> (N, 128) float32 RootSIFT (L1-normalised, square-rooted)."""
    d = descriptors.astype(np.float32)
    d /= d.sum(axis=1, keepdims=True) + 1e-12
    return np.sqrt(d)


def train_codebook(descriptors: np.ndarray, k: int, seed: int) -> np.ndarray:
    """(k, 128) float32 k-means centres of (N, 128) float32 descriptors (OpenCV, k-means++)."""
    if len(descriptors) < k:
        raise InputError(f"the map has {len(descriptors)} descriptors, fewer than --clusters {k}")
    cv2.setRNGSeed(seed)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    _, _, centres = cv2.kmeans(np.ascontiguousarray(descriptors, np.float32), k, None, criteria, 1,
                               cv2.KMEANS_PP_CENTERS)
    return centres.astype(np.float32)


def vlad(descriptors: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(k * 128,) float32 VLAD of (N, 128) float32 RootSIFT descriptors; zeros for N = 0."""
    k, dim = centres.shape
    out = np.zeros((k, dim), np.float32)
    if len(descriptors):
        d2 = (descriptors ** 2).sum(1)[:, None] - 2 * descriptors @ centres.T + (centres ** 2).sum(1)[None]
        nearest = d2.argmin(axis=1)
        np.add.at(out, nearest, descriptors)
        out -= np.bincount(nearest, minlength=k)[:, None].astype(np.float32) * centres
    norms = np.linalg.norm(out, axis=1, keepdims=True)
    out = np.where(norms > 0, out / np.maximum(norms, 1e-12), 0)  # intra-normalisation
    out = np.sign(out) * np.sqrt(np.abs(out))  # power normalisation
    return _l2(out.ravel())


def _l2(x: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    return (x / np.maximum(n, 1e-12)).astype(np.float32)


@dataclass
class VladModel:
    """A codebook (k, 128) and a PCA-whitening: mean (D,), projection (D, d) with the
    whitening folded in. describe() maps SIFT descriptors to a (d,) unit vector."""

    centres: np.ndarray
    mean: np.ndarray
    projection: np.ndarray

    def describe(self, sift: np.ndarray) -> np.ndarray:
        return _l2((vlad(rootsift(sift), self.centres) - self.mean) @ self.projection)

    def to_bytes(self) -> bytes:
        buffer = io.BytesIO()
        np.savez(buffer, centres=self.centres, mean=self.mean, projection=self.projection)
        return buffer.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> "VladModel":
        with np.load(io.BytesIO(data), allow_pickle=False) as f:
            return cls(f["centres"], f["mean"], f["projection"])


def train_whitening(vlads: np.ndarray, dim: int, power: float, shrinkage: float, images_per_dim: int = 1):
    """PCA-whitening of (n, D) training vectors: (mean (D,), projection (D, d)), d = min(dim,
    n // images_per_dim, n - 1), at least 1. Components are divided by (eigenvalue +
    shrinkage x mean eigenvalue) ** power."""
    mean = vlads.mean(axis=0)
    centred = vlads - mean
    _, s, vt = np.linalg.svd(centred, full_matrices=False)
    d = max(1, min(dim, len(vlads) // images_per_dim, len(vlads) - 1, len(s)))
    eigen = s[:d] ** 2 / max(len(vlads) - 1, 1)
    scale = (eigen + shrinkage * eigen.mean()) ** power
    return mean.astype(np.float32), (vt[:d].T / scale).astype(np.float32)


def train_vlad(store: Store, map_ids: list[int], options: DescribeOptions) -> VladModel:
    """Train the codebook on SIFT descriptors sampled evenly from the map images, and the
    whitening on the VLADs of up to ``training_images`` map images (seeded)."""
    rng = np.random.default_rng(options.seed)
    per_image = max(1, options.training_descriptors // max(len(map_ids), 1))
    sample = []
    for image_id in map_ids:
        d = store.descriptors(image_id)
        if len(d) > per_image:
            d = d[np.sort(rng.choice(len(d), per_image, replace=False))]
        sample.append(d)
    centres = train_codebook(rootsift(np.concatenate(sample)), options.clusters, options.seed)
    chosen = map_ids if len(map_ids) <= options.training_images else sorted(
        rng.choice(map_ids, options.training_images, replace=False).tolist())
    if len(chosen) < 2:
        raise InputError("VLAD's PCA-whitening needs at least 2 map images")
    raw = np.stack([vlad(rootsift(store.descriptors(i)), centres) for i in chosen])
    mean, projection = train_whitening(raw, options.pca_dim, options.whitening_power, options.whitening_shrinkage,
                                       options.images_per_dim)
    return VladModel(centres, mean, projection)


# --- TorchScript -------------------------------------------------------------------------------

class TorchScriptGlobal:
    """A user-exported network: (B, 3, h, w) RGB in [0, 1] -> (B, D) descriptors."""

    def __init__(self, path, input_size: int):
        from colmap_cd.kernel.torchscript import load_torchscript, model_spec
        self.path = path
        self.model = load_torchscript(path)
        self.input_size = input_size
        self.spec = f"{model_spec(path)},input_size={input_size}"

    def describe_batch(self, images_bgr: list[np.ndarray]) -> list[np.ndarray]:
        from colmap_cd.kernel.torchscript import forward_by_size
        out = [None] * len(images_bgr)
        for group, result, _ in forward_by_size(self.model, images_bgr, self.input_size):
            if result.ndim != 2 or result.shape[0] != len(group):
                raise InputError(f"expected ({len(group)}, D) global descriptors, "
                                 f"got {tuple(result.shape)}", path=self.path)
            values = result.float().numpy()
            if not np.all(np.isfinite(values)):
                raise InputError("the model returned non-finite descriptors", path=self.path)
            for i, v in zip(group, values):
                out[i] = _l2(v)
        return out


# --- the stage ---------------------------------------------------------------------------------

def vlad_spec(o: DescribeOptions) -> str:
    return (f"vlad:k={o.clusters},descriptors={o.training_descriptors},images={o.training_images},"
            f"pca={o.pca_dim}/{o.images_per_dim},power={o.whitening_power:g},shrinkage={o.whitening_shrinkage:g},seed={o.seed}")


class VladWorker(WorkerState):
    def __init__(self, database, model: VladModel):
        self.store = Store(database, readonly=True)
        self.model = model


def describe_image(worker: VladWorker, image_id: int):
    """One work unit: image id -> (image_id, (d,) float32 descriptor)."""
    return image_id, worker.model.describe(worker.store.descriptors(image_id))


def write_descriptors(ctx, store: Store, results: list) -> None:
    """Write a batch of describe_image results (the VLAD backend's)."""
    write_global_descriptors(store, vlad_spec(ctx.options), results)
    ctx.counts["described"] += len(results)


def summary(c: dict, o) -> Iterator[str]:
    """What the command prints of a run's counts ``c`` with options ``o``: its lines."""
    yield f"described {c['described']} of {c['map_images']} map images ({c['backend']})"


def main(ws: Workspace, options: DescribeOptions) -> dict:
    """Global descriptors of every map image that has none for this backend yet."""
    network = None
    if options.backend == "vlad":
        spec = vlad_spec(options)
    else:
        network = TorchScriptGlobal(Path(options.backend.partition(":")[2]), options.input_size)
        spec = network.spec

    def body(ctx):
        store = ctx.store
        map_ids = [int(i) for i in ctx.headers.image_ids]
        have = global_descriptor_ids(store, spec)
        todo = [i for i in map_ids if i not in have]
        ctx.counts.update(map_images=len(map_ids), to_describe=len(todo), described=0, backend=spec)
        if network is not None:
            reader = ImageReader(ws, store)
            with tqdm(total=len(todo), desc="describe", unit="image", disable=not options.progress) as bar:
                for start in range(0, len(todo), options.batch_size):
                    ids = todo[start:start + options.batch_size]
                    descriptors = network.describe_batch([reader.read(i)[0] for i in ids])
                    with store.transaction():
                        write_global_descriptors(store, spec, list(zip(ids, descriptors)))
                    ctx.counts["described"] += len(ids)
                    bar.update(len(ids))
            return
        blob = retrieval_model(store, spec)
        if blob is None:
            model = train_vlad(store, map_ids, options)
            with store.transaction():
                write_retrieval_model(store, spec, model.to_bytes(), len(map_ids), utc_now())
        else:
            model = VladModel.from_bytes(blob)
        ctx.map_units(todo, str(ws.database), model)

    return run_stage(ws, "describe", options, body, identity={"backend_identity": spec})


def load_descriptors(store: Store, spec: str | None = None,
                     by: str = "localize") -> tuple[str, dict[int, np.ndarray]]:
    """(backend spec, image_id -> (d,) descriptor) of the workspace's global descriptors; with
    spec None, the backend they were all computed with (an error when there is none or mixed).
    ``by``: the command that needs them, for the error without them."""
    specs = global_descriptor_backends(store)
    if spec is None:
        if not specs:
            require_stage(store, by, "describe")
            raise InputError("no global descriptors (describe found no map image)", path=store.path)
        if len(specs) > 1:
            raise InputError(f"global descriptors of several backends ({', '.join(specs)})", path=store.path)
        spec = specs[0]
    return spec, global_descriptors(store, spec)


def global_descriptor_backends(store: Store) -> list[str]:
    return [r[0] for r in store.conn.execute("SELECT DISTINCT backend FROM cd_global_descriptors ORDER BY backend")]


def global_descriptor_ids(store: Store, backend: str) -> set[int]:
    return {r[0] for r in store.conn.execute("SELECT image_id FROM cd_global_descriptors WHERE backend = ?",
                                             (backend,))}


def global_descriptors(store: Store, backend: str) -> dict[int, np.ndarray]:
    """image_id -> (dim,) float32 descriptor of one backend."""
    return {r[0]: np.frombuffer(r[1], np.float32) for r in store.conn.execute(
        "SELECT image_id, descriptor FROM cd_global_descriptors WHERE backend = ?", (backend,))}


def write_global_descriptors(store: Store, backend: str, results) -> None:
    """Record (image_id, (dim,) float32 descriptor) pairs."""
    store.conn.executemany(
        "INSERT OR REPLACE INTO cd_global_descriptors (image_id, backend, dim, descriptor) VALUES (?, ?, ?, ?)",
        ((int(i), backend, int(d.shape[0]), np.ascontiguousarray(d, np.float32).tobytes()) for i, d in results))


def retrieval_model(store: Store, backend: str) -> bytes | None:
    row = store.conn.execute("SELECT model FROM cd_retrieval_models WHERE backend = ?", (backend,)).fetchone()
    return None if row is None else row[0]


def write_retrieval_model(store: Store, backend: str, model: bytes, num_images: int, created_at: str) -> None:
    store.conn.execute("INSERT OR REPLACE INTO cd_retrieval_models (backend, model, num_images, created_at)"
                       " VALUES (?, ?, ?, ?)", (backend, model, int(num_images), created_at))
