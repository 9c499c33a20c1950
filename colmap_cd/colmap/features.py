"""SIFT extraction with the map's options, through COLMAP's own extractor.

Queries must be described exactly as the map was, so extraction runs pycolmap's
``extract_features`` (the code path COLMAP's feature_extractor uses) into a scratch database,
and the rows it writes are copied into the workspace database by the caller.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import pycolmap

from colmap_cd.db.store import Store
from colmap_cd.errors import InputError
from colmap_cd.kernel.matching import mutual_ratio_matches

_SIFT_FIELDS = ("max_num_features", "first_octave", "num_octaves", "octave_resolution",
                "peak_threshold", "edge_threshold", "estimate_affine_shape",
                "max_num_orientations", "upright", "darkness_adaptivity", "domain_size_pooling",
                "dsp_min_scale", "dsp_max_scale", "dsp_num_scales", "normalization")
CHUNK = 16  # images per extract_features call (the progress bar's step)
# COLMAP's CPU SIFT holds an image's scale space in float32, one image per thread: per pixel of
# its first octave (the photo upsampled for first_octave -1), 46 bytes measured on a 4000 x 3000
# photo (2.3 GB) and 72 on a 1024 x 683 one (0.2 GB); the larger is the estimate.
SIFT_BYTES_PER_PIXEL = 72
EXTRACTION_MEMORY_GB = 4.0  # what the images extracted at once may take, by default


def extraction_options_to_dict(options: pycolmap.FeatureExtractionOptions) -> dict:
    """The options that change what SIFT outputs, as JSON-ready values."""
    sift = {}
    for name in _SIFT_FIELDS:
        value = getattr(options.sift, name)
        sift[name] = value.name if name == "normalization" else value
    return {"type": options.type.name, "max_image_size": options.max_image_size, "sift": sift}


def extraction_options_from_dict(data: dict) -> pycolmap.FeatureExtractionOptions:
    """Inverse of extraction_options_to_dict; missing keys keep COLMAP's defaults."""
    options = pycolmap.FeatureExtractionOptions()
    unknown = set(data) - {"type", "max_image_size", "sift"}
    unknown |= {f"sift.{k}" for k in set(data.get("sift", {})) - set(_SIFT_FIELDS)}
    if unknown:
        raise InputError(f"unknown feature extraction options: {', '.join(sorted(unknown))}")
    if data.get("type", "SIFT") != "SIFT":
        raise InputError(f"feature extractor {data['type']!r} is not available (pip's pycolmap has SIFT only)")
    if "max_image_size" in data:
        options.max_image_size = int(data["max_image_size"])
    for name, value in data.get("sift", {}).items():
        if name == "normalization":
            members = pycolmap.Normalization.__members__
            if value not in members:
                raise InputError(f"unknown SIFT normalization {value!r} (one of {', '.join(members)})")
            value = members[value]
        setattr(options.sift, name, value)
    return options


def extraction_bytes(width: int, height: int, options: pycolmap.FeatureExtractionOptions) -> int:
    """The memory COLMAP's CPU SIFT takes for one width x height image with ``options`` (its
    max_image_size and first octave)."""
    longest = max(width, height)
    scale = min(1.0, options.max_image_size / longest) if options.max_image_size > 0 else 1.0
    upsampled = 2.0 ** -min(options.sift.first_octave, 0)
    return int(width * height * (scale * upsampled) ** 2 * SIFT_BYTES_PER_PIXEL)


def extraction_threads(num_threads: int, image_bytes: int, memory_gb: float) -> int:
    """Threads for images of ``image_bytes`` each (one image per thread) within ``memory_gb``:
    ``num_threads`` (-1: every core) or fewer, at least one."""
    threads = num_threads if num_threads > 0 else os.cpu_count() or 1
    return max(1, min(threads, int(memory_gb * 2**30) // max(image_bytes, 1)))


def extract_sift(image_dir: Path, names: list[str], options: pycolmap.FeatureExtractionOptions,
                 num_threads: int = -1, progress: bool = True, sizes: dict[str, tuple[int, int]] | None = None,
                 memory_gb: float = EXTRACTION_MEMORY_GB) -> dict[str, tuple]:
    """Extract SIFT for ``names`` (relative to image_dir) with COLMAP's extractor.

    ``sizes`` (name -> (width, height)), when known, bound the memory: each chunk of images runs on
    as many of ``num_threads`` threads as keep its largest images' scale spaces within ``memory_gb``
    (a 4,000 x 3,000 photo takes about 3 GB at COLMAP's defaults).
    Returns name -> (keypoints (rows, cols, blob), descriptors (type, rows, cols, blob)) in
    COLMAP's database layout. Raises InputError for an image COLMAP cannot read.
    """
    if not names:
        return {}
    options = extraction_options_from_dict(extraction_options_to_dict(options))
    out = {}
    with tempfile.TemporaryDirectory(prefix="colmap_cd_sift_") as tmp:
        db_path = Path(tmp) / "features.db"
        from tqdm import tqdm  # here: a command that fails first need not load it
        bar = tqdm(total=len(names), desc="extract SIFT", unit="img", disable=not progress)
        for start in range(0, len(names), CHUNK):
            chunk = names[start:start + CHUNK]
            largest = max((extraction_bytes(*sizes[n], options) for n in chunk if n in (sizes or {})), default=0)
            options.num_threads = extraction_threads(num_threads, largest, memory_gb)
            pycolmap.extract_features(db_path, image_dir, image_names=chunk,
                                      camera_mode=pycolmap.CameraMode.PER_IMAGE,
                                      extraction_options=options, device=pycolmap.Device.cpu)
            bar.update(len(chunk))
        bar.close()
        with Store(db_path) as scratch:
            ids = scratch.image_ids_by_name()
            missing = [n for n in names if n not in ids]
            if missing:
                raise InputError("COLMAP could not read this image", path=image_dir / missing[0])
            rows = scratch.feature_rows([ids[n] for n in names])
            for name in names:
                keypoints, descriptors = rows[ids[name]]
                if keypoints is None or descriptors is None:
                    raise InputError("COLMAP extracted no features", path=image_dir / name)
                out[name] = (keypoints, descriptors)
    return out


# Below these shares the queries' features are not the map's: init says so.
MIN_KEYPOINT_AGREEMENT = 0.9
MIN_DESCRIPTOR_AGREEMENT = 0.9
KEYPOINT_TOLERANCE_PX = 0.5
# Descriptors of one keypoint agree when their L2 distance is below this share of a SIFT
# descriptor's norm (512 for COLMAP's uint8 descriptors, whatever the normalisation's scale).
DESCRIPTOR_TOLERANCE = 0.1
# A stored keypoint is found again by matching when its mutual ratio-test match among the
# re-extracted features lies this close: what query-map matching depends on.
MATCHED_TOLERANCE_PX = 2.0
MIN_MATCHED = 0.8


def feature_agreement(image_dir: Path, images: list[tuple[str, np.ndarray, np.ndarray]],
                      options: pycolmap.FeatureExtractionOptions, num_threads: int = -1) -> dict:
    """Re-extract some map images with this toolkit's extractor and compare with the features
    stored in the map's database, as queries will be compared with them.

    images: (name, stored keypoints (N, >=2) pixels, stored descriptors (N, 128) uint8).
    Returns {"images", "keypoints" (stored, over all images), "keypoints_within" (the share of
    stored keypoints with a re-extracted one within KEYPOINT_TOLERANCE_PX), "descriptors_agree"
    (the share of those whose nearest re-extracted descriptor there is within
    DESCRIPTOR_TOLERANCE of the stored one), "agree" (both shares above their minimum),
    "matched" (the share of stored keypoints whose mutual ratio-test match among the re-extracted
    descriptors lies within MATCHED_TOLERANCE_PX: found again as a query's feature would be),
    "matchable" (that share at least MIN_MATCHED), "extractor" (what re-extracted)}.
    """
    from scipy.spatial import cKDTree
    extracted = extract_sift(image_dir, [name for name, _, _ in images], options, num_threads, progress=False)
    total = within = same = matched = 0
    for name, stored_kp, stored_desc in images:
        (_, cols, kp_blob), (_, _, _, desc_blob) = extracted[name]
        kp = np.frombuffer(kp_blob, np.float32).reshape(-1, cols)[:, :2]
        desc = np.frombuffer(desc_blob, np.uint8).reshape(-1, 128).astype(np.float32)
        total += len(stored_kp)
        if len(stored_kp) == 0 or len(kp) == 0:
            continue
        pairs, _ = mutual_ratio_matches(stored_desc, desc)
        offsets = np.linalg.norm(np.asarray(stored_kp[pairs[:, 0], :2], np.float64) - kp[pairs[:, 1]], axis=1)
        matched += int((offsets <= MATCHED_TOLERANCE_PX).sum())
        tree = cKDTree(kp)
        near = tree.query_ball_point(np.asarray(stored_kp[:, :2], np.float64), KEYPOINT_TOLERANCE_PX)
        for i, candidates in enumerate(near):
            if not candidates:
                continue
            within += 1
            a = stored_desc[i].astype(np.float32)
            best = np.linalg.norm(desc[candidates] - a, axis=1).min()
            same += int(best <= DESCRIPTOR_TOLERANCE * max(float(np.linalg.norm(a)), 1.0))
    keypoints_within = within / total if total else 0.0
    descriptors_agree = same / within if within else 0.0
    share_matched = matched / total if total else 0.0
    return {"images": len(images), "keypoints": total, "keypoints_within": round(keypoints_within, 4),
            "descriptors_agree": round(descriptors_agree, 4), "matched": round(share_matched, 4),
            "matchable": bool(share_matched >= MIN_MATCHED), "extractor": f"pycolmap {pycolmap.__version__}",
            "agree": bool(keypoints_within >= MIN_KEYPOINT_AGREEMENT and descriptors_agree >= MIN_DESCRIPTOR_AGREEMENT)}
