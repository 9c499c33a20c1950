"""Evaluation of the pair change masks against ground-truth masks.

Ground truth: ``DIR/<image name>.png`` (the name's extension replaced), non-zero = change. Each
pair's mask is compared with its image's ground truth over the pair's common area (the other
image's footprint warped by H, where the pair can say anything), pooled over all pairs into one
confusion matrix (as CSNet's evaluation does) and also averaged over pairs.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError
from .formats import validate_image_name
from .homography import footprint
from .metrics import confusion, scores
from .workspace import Workspace, open_workspace


@dataclass
class MaskEvaluation:
    side: str
    num_pairs: int
    pooled: dict
    mean: dict


def evaluate_masks(ws: Workspace, gt_dir: Path, side: str = "map") -> MaskEvaluation:
    if side not in ("map", "query"):
        raise InputError(f"--side must be map or query, got {side!r}")
    gt_dir = Path(gt_dir)
    if not gt_dir.is_dir():
        raise InputError(f"{gt_dir}: no such ground-truth folder")
    store, _ = open_workspace(ws)
    try:
        images = store.images()
        cameras = store.cameras()
        rows = store.pair_masks(side)
    finally:
        store.close()
    if not rows:
        raise InputError(f"{ws.database}: no {side}-side pair masks; run 'colmap-cd detect' first")
    total = np.zeros((2, 2), np.int64)
    per_pair = []
    for pair_id, query_id, map_id, H, mask in rows:
        this, other = (map_id, query_id) if side == "map" else (query_id, map_id)
        Hs = H if side == "map" else np.linalg.inv(H)
        name = images[this].name
        path = gt_dir / Path(validate_image_name(name, str(gt_dir))).with_suffix(".png")
        gt = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if gt is None:
            raise InputError(f"{path}: missing or unreadable ground-truth mask")
        if gt.shape != mask.shape:
            raise InputError(f"{path}: ground truth is {gt.shape[1]}x{gt.shape[0]}, the mask "
                             f"{mask.shape[1]}x{mask.shape[0]}")
        oc = cameras[images[other].camera_id]
        valid = footprint(Hs, (oc.width, oc.height), (mask.shape[1], mask.shape[0]))
        cm = confusion(gt, mask, valid)
        total += cm
        per_pair.append(scores(cm))
    mean = {k: float(np.mean([p[k] for p in per_pair])) for k in per_pair[0]}
    return MaskEvaluation(side, len(rows), scores(total), mean)
