"""Change-mask metrics as the paper's supplementary defines them, for two classes
(0 background, 1 change). p_ij counts pixels of true class i predicted as class j,
s_i = sum_j p_ij, s = sum_i s_i:

    IoU_i = p_ii / (s_i + sum_j p_ji - p_ii)
    mIOU  = (1 / n_cl) sum_i IoU_i                 (n_cl = 2)
    fwIOU = (1 / s) sum_i s_i IoU_i
    F1    = 2 TP / (2 TP + FP + FN)                 (of the change class)
"""

from __future__ import annotations

import numpy as np


def confusion(gt: np.ndarray, pred: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """(2, 2) int64 p_ij over the valid pixels; gt and pred are uint8 masks, binarised at > 127
    as CSNet's evaluation code does (0/255 masks are unaffected)."""
    g = np.asarray(gt) > 127
    p = np.asarray(pred) > 127
    if valid is not None:
        g, p = g[valid], p[valid]
    return np.bincount(2 * g.ravel().astype(np.int64) + p.ravel(), minlength=4).reshape(2, 2)


def scores(p: np.ndarray) -> dict:
    """fwIOU, mIOU, F1 (and precision, recall of the change class) of a confusion matrix.
    A class absent from both truth and prediction has IoU 1 (nothing to get wrong)."""
    p = np.asarray(p, dtype=np.float64)
    s_i = p.sum(axis=1)
    predicted = p.sum(axis=0)
    union = s_i + predicted - np.diag(p)
    iou = np.where(union > 0, np.diag(p) / np.where(union > 0, union, 1), 1.0)
    s = s_i.sum()
    tp, fp, fn = p[1, 1], p[0, 1], p[1, 0]
    f1 = 2 * tp / (2 * tp + fp + fn) if (2 * tp + fp + fn) > 0 else 1.0
    return {
        "fwIOU": float((s_i * iou).sum() / s) if s > 0 else 1.0,
        "mIOU": float(iou.mean()),
        "F1": float(f1),
        "precision": float(tp / (tp + fp)) if tp + fp > 0 else 1.0,
        "recall": float(tp / (tp + fn)) if tp + fn > 0 else 1.0,
    }
