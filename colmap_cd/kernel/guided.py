"""The guided descriptor test of QMCHANGE: is a keypoint's patch still where H (and the lenses)
transfer it in the other image? Its SIFT descriptor is compared with the other image's descriptor
at the transferred frame, against a threshold calibrated on the pair (a quantile of the distances
to unrelated positions), optionally over a 3 x 3 search around it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from colmap_cd.kernel.lens import ImageTransfer
from colmap_cd.kernel.pair_inputs import DetectOptions, SideInputs


def _sift_at(gray: np.ndarray, frames: np.ndarray, octave_shift: float = 0.0) -> np.ndarray:
    """(N, 128) float32 OpenCV SIFT descriptors of gray at frames (N, 4): x, y (px), size (px
    diameter), angle (rad); computed in one pass over the image pyramid.

    Each frame is put in a pyramid octave and layer by its scale (sigma = size / 2), so a
    descriptor is sampled from an image blurred and subsampled to its scale: anti-aliased, and
    a fixed number of pixels per descriptor whatever its size. The octave is the one SIFT's
    detector would take (sigma in [1.6, 3.2) x 2^octave) for a scale octave_shift octaves
    larger: frames in the upper part of an octave go to the next, coarser one, at its first
    layer (blurred up to 2^octave_shift times more than the frame's scale), where the
    descriptor's window has a quarter of the pixels (its cost grows with sigma^2 in an octave).
    """
    sift = cv2.SIFT_create()  # 0.4 us: one per call, nothing shared between threads
    out = np.zeros((len(frames), 128), np.float32)
    if len(frames) == 0:
        return out
    points, sizes, angles = frames[:, :2], frames[:, 2], frames[:, 3]
    sigma = np.maximum(np.asarray(sizes, np.float64) / 2, 1e-3)
    octave = np.clip(np.floor(np.log2(sigma / 1.6) + octave_shift), 0, 7).astype(int)
    layer = np.clip(np.round(3 * np.log2(sigma / (1.6 * 2.0 ** octave))), 0, 3).astype(int)
    # Python floats and ints (tolist): cv2.KeyPoint converts numpy scalars slowly.
    keypoints = list(map(cv2.KeyPoint, points[:, 0].tolist(), points[:, 1].tolist(), sizes.tolist(),
                         (np.degrees(angles) % 360.0).tolist(), [0.0] * len(frames),
                         (octave | (layer << 8)).tolist(), range(len(frames))))
    kept, desc = sift.compute(gray, keypoints)
    if desc is not None:
        out[[k.class_id for k in kept]] = desc
    return out


# The 3 x 3 search of the guided test in steps, offset-major; the middle one is no offset.
SEARCH_OFFSETS = np.array([(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)], np.float64)
# The guided test's null distribution is estimated on at most this many keypoints per side.
NULL_SAMPLES = 200


@dataclass
class _GuidedFrames:
    """Frames of one image's candidate keypoints, here and transferred into the other image."""
    idx: np.ndarray  # (n,) keypoint indices (candidates whose frame transfers)
    here: np.ndarray  # (n, 4) x, y, size (diameter, px), angle (rad) in this image
    there: np.ndarray  # (k, n, 4) the same in the other image at the k search offsets (9, or 1 without search)

    @property
    def centre(self) -> int:
        """Index of the offset (0, 0) in ``there``."""
        return len(self.there) // 2


def _guided_frames(this: SideInputs, other_from_this: ImageTransfer, candidate: np.ndarray,
                   options: DetectOptions, kp_there: np.ndarray | None = None) -> _GuidedFrames:
    """kp_there (N, 2): where this image's keypoints are in the other image, when known better
    than by the transfer (parallax); scale and orientation still come from the transfer."""
    idx = np.nonzero(candidate)[0]
    kp, scale, angle = this.kp[idx], this.frames[idx, 0], this.frames[idx, 1]
    size = np.maximum(2.0 * scale, options.guided_min_size_px)
    tip = kp + np.stack([np.cos(angle), np.sin(angle)], axis=1) * size[:, None] / 2
    there, tip_there = other_from_this.points(kp), other_from_this.points(tip)
    axis = tip_there - there
    if kp_there is not None:
        there = kp_there[idx]
    size_there = 2 * np.linalg.norm(axis, axis=1)
    angle_there = np.arctan2(axis[:, 1], axis[:, 0])
    ok = np.all(np.isfinite(there), axis=1) & np.isfinite(size_there) & (size_there > 0)
    n = int(ok.sum())
    here = np.column_stack([kp[ok], size[ok], angle[ok]])
    offsets = options.guided_search_px * SEARCH_OFFSETS if options.guided_search_px > 0 else np.zeros((1, 2))
    shifted = there[ok][None] + offsets[:, None]
    there = np.concatenate([shifted, np.broadcast_to(np.column_stack([size_there[ok], angle_there[ok]]),
                                                     (len(offsets), n, 2))], axis=2)
    return _GuidedFrames(idx[ok], here, there)


class _GuidedTest:
    """The guided test of one image's keypoints, in two rounds of descriptors.

    Round 1: the keypoints' own descriptors, the other image's at the transferred frames with
    no offset, and, for the null, at every offset of an unrelated keypoint's transferred frame
    (a derangement of at most NULL_SAMPLES keypoints). A keypoint is unchanged when the best of
    its distances over the search is below the null's quantile, so one whose centre distance
    already is needs no search; round 2 computes the other offsets for the rest only (most
    keypoints of a pair are unchanged, and most of those are found at the centre).
    """

    def __init__(self, frames: _GuidedFrames, quantile: float):
        self.frames, self.quantile = frames, quantile
        n = len(frames.idx)
        rng = np.random.default_rng(0)
        unrelated = rng.permutation(n)
        unrelated = np.where(unrelated == np.arange(n), (unrelated + 1) % n, unrelated)
        self.sample = np.sort(rng.choice(n, NULL_SAMPLES, replace=False)) if n > NULL_SAMPLES else np.arange(n)
        self.partners = unrelated[self.sample]
        self.found = np.zeros(n, bool)
        self.rest = np.zeros(0, int)
        self.threshold = -np.inf  # below 2 keypoints there is no null: nothing is found

    def first_there(self) -> np.ndarray:
        """(n + 9 k, 4) frames in the other image for round 1: the centres, then the null's."""
        there = self.frames.there
        return np.vstack([there[self.frames.centre], there[:, self.partners].reshape(-1, 4)])

    def first(self, here_desc: np.ndarray, there_desc: np.ndarray) -> None:
        """here_desc (n, 128) at this image's frames, there_desc (n + k s, 128) at first_there()."""
        n = len(self.frames.idx)
        self.here_desc = here_desc
        if n < 2:
            return
        null_desc = there_desc[n:].reshape(len(self.frames.there), len(self.sample), 128)
        null = np.linalg.norm(null_desc - here_desc[self.sample][None], axis=2).min(0)
        self.threshold = np.quantile(null, self.quantile)
        self.found = np.linalg.norm(there_desc[:n] - here_desc, axis=1) <= self.threshold
        if len(self.frames.there) > 1:
            self.rest = np.nonzero(~self.found)[0]

    def second_there(self) -> np.ndarray:
        """((k - 1) r, 4) frames in the other image for round 2: the other offsets of the rest."""
        offsets = np.delete(np.arange(len(self.frames.there)), self.frames.centre)
        return self.frames.there[offsets][:, self.rest].reshape(-1, 4)

    def second(self, there_desc: np.ndarray) -> None:
        if len(self.rest) == 0:
            return
        there_desc = there_desc.reshape(len(self.frames.there) - 1, len(self.rest), 128)
        best = np.linalg.norm(there_desc - self.here_desc[self.rest][None], axis=2).min(0)
        self.found[self.rest] = best <= self.threshold

    def unchanged(self, num_keypoints: int) -> np.ndarray:
        """(num_keypoints,) bool: the candidates found in the other image."""
        out = np.zeros(num_keypoints, bool)
        out[self.frames.idx] = self.found
        return out


def guided_unchanged(a: SideInputs, b: SideInputs, b_from_a: ImageTransfer, candidate_a: np.ndarray,
                     candidate_b: np.ndarray, options: DetectOptions,
                     a_in_b: np.ndarray | None = None, b_in_a: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(N_a,), (N_b,) bool: candidate keypoints of each image whose patch is still there in the other.

    Detectors do not fire again on the same structure under other light or season, so the nearest
    detected keypoint test misses much of what is unchanged. Here each image's SIFT descriptor at
    a keypoint is compared with the other image's descriptor at the transferred frame (position,
    scale and orientation through the homography and the lenses; with ``guided_search_px`` the best
    of a 3 x 3 search of that step, for residual misalignment). The threshold is calibrated per pair: the
    ``guided_quantile`` quantile of the same distance to unrelated positions (another keypoint's
    transferred frame), so a pair with harsher changes in light is judged as fairly. Each image's
    descriptors of one round, its own frames and those transferred into it, come from one pass
    over its pyramid (``_GuidedTest`` has the two rounds).
    """
    if a.gray is None or b.gray is None or a.frames is None or b.frames is None:
        raise ValueError("the guided test needs both images and the keypoints' frames (SideInputs.gray, .frames)")
    fa = _guided_frames(a, b_from_a, candidate_a, options, a_in_b)
    fb = _guided_frames(b, b_from_a.inverse(), candidate_b, options, b_in_a)
    test_a, test_b = _GuidedTest(fa, options.guided_quantile), _GuidedTest(fb, options.guided_quantile)
    shift = options.guided_octave_shift
    own_a, a_at_b_frames = _described(a, fa, test_b.first_there(), shift)
    own_b, b_at_a_frames = _described(b, fb, test_a.first_there(), shift)
    test_a.first(own_a, b_at_a_frames)
    test_b.first(own_b, a_at_b_frames)
    test_a.second(_sift_at(b.gray, test_a.second_there(), shift))
    test_b.second(_sift_at(a.gray, test_b.second_there(), shift))
    return test_a.unchanged(len(a.kp)), test_b.unchanged(len(b.kp))


def guided_found(a: SideInputs, b: SideInputs, b_from_a: ImageTransfer, candidate_a: np.ndarray,
                 a_in_b: np.ndarray, options: DetectOptions) -> np.ndarray:
    """(N_a,) bool: candidate keypoints of image a whose patch is still at ``a_in_b`` (N_a, 2)
    in image b: the guided test of one side (``guided_unchanged``), for a pair placed by poses
    and not aligned (``pose_probe``); ``b_from_a`` gives the frames' scale and orientation."""
    if a.gray is None or b.gray is None or a.frames is None:
        raise ValueError("the guided test needs both images and a's keypoints' frames (SideInputs.gray, .frames)")
    frames = _guided_frames(a, b_from_a, candidate_a, options, a_in_b)
    test = _GuidedTest(frames, options.guided_quantile)
    shift = options.guided_octave_shift
    own, _ = _described(a, frames, np.zeros((0, 4)), shift)
    test.first(own, _sift_at(b.gray, test.first_there(), shift))
    test.second(_sift_at(b.gray, test.second_there(), shift))
    return test.unchanged(len(a.kp))


def _described(side: SideInputs, frames: _GuidedFrames, other_frames: np.ndarray,
               octave_shift: float) -> tuple[np.ndarray, np.ndarray]:
    """((n, 128), (m, 128)) float32 descriptors of side's image at its own frames (frames.here,
    remembered in side.own_desc) and at other_frames (m, 4), in one pass over its pyramid."""
    if side.own_desc is None:
        side.own_desc = np.zeros((len(side.kp), 128), np.float32)
        side.described = np.zeros(len(side.kp), bool)
    new = ~side.described[frames.idx]
    num_new = int(new.sum())
    desc = _sift_at(side.gray, np.vstack([frames.here[new], other_frames]), octave_shift)
    side.own_desc[frames.idx[new]] = desc[:num_new]
    side.described[frames.idx[new]] = True
    return side.own_desc[frames.idx], desc[num_new:]
