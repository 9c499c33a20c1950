"""Change detection between any two photos of one place, without a COLMAP workspace.

``compare_images`` runs what ``detect`` runs on a pair, on two image arrays: pycolmap SIFT on
both, an alignment (``auto``/``5dof``/``8dof`` as QMALIGN finds it, or ``identity`` for pairs
that are aligned already), and the QMCHANGE kernel (``change_masks.detect_pair``) with image A in the
map's role and every keypoint treated as 3D-backed (no depth filter: there is no 3D). The result
is A's combined change mask.

Some defaults differ from detect's (``COMPARE_DEFAULTS``): the guided test searches 3 x 3
positions 12 px apart, because one homography (or none) leaves off-plane structure off by
pixels, while detect places map keypoints by their 3D points; it samples descriptors at the
frames' own octaves; and a segment is judged by the votes smoothed over 10 px, their changed
share averaged over its pixels at three segment scales and taken as 0 where the votes are
sparse (``vote_blur_px``, ``segment_scales``, ``segment_min_density``), because without
semantics or 3D points a sky's or a bus's few changed keypoints would mark all of a wide
segment. With a semantic backend (``--semantics``) the defaults are issue 24's
(``COMPARE_DEFAULTS_WITH_SEMANTICS``): 4 px search, segments by their own votes, density 0.5.
The figures behind them: benchmarks/README.md (``compare_sets.py``, ``compare_tsunami.py``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from colmap_cd.errors import InputError
from colmap_cd.kernel.alignment import AlignOptions, align_features
from colmap_cd.kernel.change_masks import detect_pair, keypoint_frames
from colmap_cd.kernel.homography import warp_image
from colmap_cd.kernel.keypoint_states import KeypointState
from colmap_cd.kernel.pair_inputs import DetectOptions, SideInputs
from colmap_cd.kernel.segmentation.semantic import excluded_ids, semantic_backend
from colmap_cd.kernel.segmentation.visual import segment_backend, segmentations_at
from colmap_cd.kernel.working_size import homography_to_photo, mask_to_photo, resized, working_size_of
from colmap_cd.options import Options, option, option_of

ALIGN_MODES = ("auto", "5dof", "8dof", "identity")
# DetectOptions fields whose defaults differ for compare. Descriptors at the frames' own octaves:
# with the search, TSUNAMI's F1 was 0.573 at 0 and 0.562 at detect's 0.5. The segment rule (votes
# smoothed, three segment scales, density, ratio) and the search: TSUNAMI's even pairs, the
# synthetic streets and the planted posters (compare_tsunami.py, compare_sets.py).
COMPARE_DEFAULTS = {"guided_search_px": 12.0, "guided_octave_shift": 0.0, "vote_blur_px": 10.0,
                    "segment_scales": (100.0, 1600.0), "segment_min_density": 0.3, "segment_change_ratio": 0.6}
# With label maps the excluded classes keep skies and roads out and segments judged by their own
# votes do better (the sample street's pairs with its label maps: F1 0.800 against 0.699).
COMPARE_DEFAULTS_WITH_SEMANTICS = {"guided_search_px": 4.0, "guided_octave_shift": 0.0, "segment_min_density": 0.5}


@dataclass
class CompareOptions(Options):
    image_a: Path = option(help="the image whose change mask is written", positional=True, metavar="A")
    image_b: Path = option(help="the other image", positional=True, metavar="B")
    out: Path = option(help="change mask of A (.png, 255 = changed)", metavar="MASK.png")
    align: str = option("auto", "homography between the images (QMALIGN's 5-DOF/8-DOF, auto: the better), or "
                        "identity for pairs aligned already", choices=ALIGN_MODES)
    min_inliers: int = option_of(AlignOptions, "min_inliers")
    overlay: Path | None = option(None, "also write A blended with B warped, changes in red", metavar="FILE")
    gt: Path | None = option(None, "a ground-truth mask of A: print F1, precision, recall", metavar="MASK.png")


def compare_options(**kw) -> DetectOptions:
    """compare's kernel options: detect's defaults but COMPARE_DEFAULTS (with a semantic backend in
    ``kw``: COMPARE_DEFAULTS_WITH_SEMANTICS), then ``kw``."""
    with_semantics = kw.get("semantics", "none") not in ("none", "", None)
    return DetectOptions(**{**(COMPARE_DEFAULTS_WITH_SEMANTICS if with_semantics else COMPARE_DEFAULTS), **kw})


@dataclass
class Comparison:
    mask: np.ndarray  # (h, w) uint8 0/255 change mask of image A
    a_from_b: np.ndarray  # (3, 3) homography taking image B's pixels to image A's (the photos')
    alignment: str  # identity | 5dof | 8dof
    num_inliers: int | None  # alignment inliers (None for identity)
    num_keypoints: tuple  # (A, B), found at the working size (DetectOptions.working_size)
    num_changed: tuple  # changed keypoints (A, B)
    num_unchanged: tuple  # unchanged keypoints (A, B)

    @property
    def changed_fraction(self) -> float:
        return float((self.mask > 0).mean())


def read_image(path: Path) -> np.ndarray:
    """(h, w, 3) uint8 BGR; InputError naming the file when it is missing or not an image."""
    path = Path(path)
    if not path.is_file():
        raise InputError("no such image", path=path)
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise InputError("not a readable image", path=path)
    return image


class SiftExtractor:
    """pycolmap's SIFT (COLMAP's defaults unless given) on BGR arrays."""

    def __init__(self, options: pycolmap.FeatureExtractionOptions | None = None):
        options = options or pycolmap.FeatureExtractionOptions()
        options.num_threads = 1
        self.extractor = pycolmap.FeatureExtractor.create(options, pycolmap.Device.cpu)

    def __call__(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 6) keypoints (x, y, a11, a12, a21, a22) and (N, 128) uint8 descriptors, as COLMAP's
        feature_extractor stores them in a database."""
        gray = np.ascontiguousarray(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32) / 255.0)
        keypoints, descriptors = self.extractor.extract_from_float32_array(gray)
        frames = np.array([(k.x, k.y, k.a11, k.a12, k.a21, k.a22) for k in keypoints], np.float64).reshape(-1, 6)
        return frames, np.asarray(descriptors.data, np.uint8).reshape(-1, 128)


def compare_images(image_a: np.ndarray, image_b: np.ndarray, options: DetectOptions | None = None,
                   align: str = "auto", align_options: AlignOptions | None = None,
                   semantics=None, segments=None, names=("a", "b"), extractor: SiftExtractor | None = None
                   ) -> Comparison:
    """A's change mask against B (BGR arrays, any sizes).

    semantics / segments: backends as built by ``semantic_backend`` / ``segment_backend``
    (default: none / the options' segments); names: the images' names for a label-map backend.
    Raises InputError when ``align`` is not ``identity`` and the pair does not align.
    """
    options = options or compare_options()
    if align not in ALIGN_MODES:
        raise InputError(f"--align must be one of {', '.join(ALIGN_MODES)}, got {align!r}")
    semantics = semantics or semantic_backend("none")
    segments = segments or segment_backend(options.segments, options.superpixels)
    extractor = extractor or SiftExtractor()
    sides = []
    for name, image in zip(names, (image_a, image_b)):
        # Features, segments and votes at the working size; the mask comes back at the photo's.
        photo_size = (image.shape[1], image.shape[0])
        size = working_size_of(photo_size, options.working_size)
        working = resized(image, size)
        keypoints, descriptors = extractor(working)
        labels = semantics.predict(name, image)
        n = len(keypoints)
        sides.append(SideInputs(
            kp=keypoints[:, :2], desc=descriptors, has_3d=np.ones(n, bool), depth=np.full(n, np.inf),
            labels=resized(labels, size, labels=True) if labels is not None else None,
            segments=segments.predict(working), size=size, gray=cv2.cvtColor(working, cv2.COLOR_BGR2GRAY),
            frames=keypoint_frames(keypoints), photo_size=photo_size if size != photo_size else None,
            more_segments=segmentations_at(working, options.segment_scales, options.superpixels.felzenszwalb_sigma)))
    a, b = sides
    num_inliers = None
    if align == "identity":
        a_from_b, model = np.eye(3), "identity"
    else:
        align_options = align_options or AlignOptions(model=align)
        if align_options.model != align:
            raise InputError(f"--align {align} conflicts with the alignment options' model {align_options.model}")
        result = align_features(b.kp, b.desc, a.kp, a.desc, align_options, centre_query=(b.size[0] / 2, b.size[1] / 2),
                                centre_map=(a.size[0] / 2, a.size[1] / 2), map_size=a.size)
        if result.status != "aligned":
            raise InputError(f"the images do not align ({result.reason}); for a pair that is aligned "
                             "already pass --align identity")
        a_from_b, model, num_inliers = result.H, result.model, result.num_inliers
    side_a, side_b = detect_pair(a, b, a_from_b, excluded_ids(options.excluded_classes), options)
    return Comparison(
        mask=mask_to_photo(side_a.mask, a), a_from_b=homography_to_photo(a_from_b, a, b), alignment=model,
        num_inliers=num_inliers,
        num_keypoints=(len(a.kp), len(b.kp)),
        num_changed=tuple(int((s.states == KeypointState.CHANGED).sum()) for s in (side_a, side_b)),
        num_unchanged=tuple(int((s.states == KeypointState.UNCHANGED).sum()) for s in (side_a, side_b)))


def image_difference(image_a: np.ndarray, image_b: np.ndarray, a_from_b: np.ndarray | None = None) -> np.ndarray:
    """(h, w) float32 change score of A by normalised image differencing, the baseline compare is
    measured against: B warped onto A (identity by default), both grey images standardised to
    zero mean and unit variance, their absolute difference blurred (Gaussian, sigma 3 px)."""
    if a_from_b is not None:
        image_b = warp_image(image_b, a_from_b, (image_a.shape[1], image_a.shape[0]))

    def standardise(image):
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32)
        return (grey - grey.mean()) / max(float(grey.std()), 1e-6)
    return cv2.GaussianBlur(np.abs(standardise(image_a) - standardise(image_b)), (0, 0), 3.0)


def overlay(image_a: np.ndarray, image_b: np.ndarray, a_from_b: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(h, w, 3) uint8: A blended with B warped onto it, the changed area tinted red and outlined."""
    warped = warp_image(image_b, a_from_b, (image_a.shape[1], image_a.shape[0]))
    out = cv2.addWeighted(image_a, 0.5, warped, 0.5, 0.0)
    changed = mask > 0
    out[changed] = (0.5 * out[changed] + np.array([0, 0, 127.5])).astype(np.uint8)
    contours, _ = cv2.findContours(changed.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(out, contours, -1, (0, 0, 255), 1)
    return out


def write_image_atomically(path: Path, image: np.ndarray) -> None:
    """Write an image through a temporary file in the same folder, so no half-written file is
    left behind; InputError when the folder does not exist or the format is unknown."""
    path = Path(path)
    if not path.parent.is_dir():
        raise InputError("no such output folder", path=path.parent)
    if path.suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise InputError("the output must be .png, .jpg or .jpeg", path=path)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        if not cv2.imwrite(str(tmp), image):
            raise InputError("could not be written", path=path)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def compare_files(o: CompareOptions, kernel: DetectOptions) -> dict:
    """``colmap-cd compare``: image A against image B with the detect kernel's ``kernel``
    options; A's change mask written to o.out (and A with B warped onto it, changes in red, to
    o.overlay). Returns what the command prints: {"out", "changed_fraction", "alignment",
    "num_inliers", "num_keypoints", "num_changed", "num_unchanged"} and, with o.gt, "scores"
    (F1, precision, recall, ... against that mask)."""
    from colmap_cd.kernel.metrics import confusion, scores
    a, b = read_image(o.image_a), read_image(o.image_b)
    gt = None
    if o.gt is not None:
        gt = cv2.imread(str(o.gt), cv2.IMREAD_GRAYSCALE)
        if gt is None:
            raise InputError("missing or unreadable ground-truth mask", path=o.gt)
        if gt.shape != a.shape[:2]:
            raise InputError(f"ground truth is {gt.shape[1]}x{gt.shape[0]}, {o.image_a} is {a.shape[1]}x{a.shape[0]}",
                             path=o.gt)
    for out in (o.out, o.overlay):
        if out is not None and not Path(out).parent.is_dir():
            raise InputError("no such output folder", path=Path(out).parent)
    align_options = None if o.align == "identity" else AlignOptions(model=o.align, min_inliers=o.min_inliers)
    result = compare_images(a, b, kernel, align=o.align, align_options=align_options,
                            semantics=semantic_backend(kernel.semantics),
                            segments=segment_backend(kernel.segments, kernel.superpixels),
                            names=(Path(o.image_a).name, Path(o.image_b).name))
    write_image_atomically(Path(o.out), result.mask)
    if o.overlay is not None:
        write_image_atomically(Path(o.overlay), overlay(a, b, result.a_from_b, result.mask))
    out = {"out": str(o.out), "changed_fraction": result.changed_fraction, "alignment": result.alignment,
           "num_inliers": result.num_inliers, "num_keypoints": list(result.num_keypoints),
           "num_changed": list(result.num_changed), "num_unchanged": list(result.num_unchanged)}
    if gt is not None:
        out["scores"] = scores(confusion(gt, result.mask))
    return out
