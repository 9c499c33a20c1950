"""What the change test of one pair takes: each image as ``SideInputs`` (keypoints, descriptors,
rasters, lens) and the test's options (``DetectOptions``, the detect stage's too)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from colmap_cd.kernel.lens import Lens
from colmap_cd.kernel.segmentation.semantic import DEFAULT_EXCLUDED, excluded_ids
from colmap_cd.kernel.segmentation.visual import SuperpixelOptions
from colmap_cd.options import StageOptions, option, resolved_spec

MATCH_TESTS = ("guided", "detected", "both")


@dataclass
class DetectOptions(StageOptions):
    semantics: str = option("none", "semantic classes: none, geometry (ground and sky from the map's own geometry), "
                            "labels:DIR (label maps, DIR/<image name>.png, ADE20K ids) or torchscript:PATH",
                            metavar="BACKEND")
    segments: str = option("felzenszwalb", "visual segments: felzenszwalb, felzenszwalb-opencv, slic, none or "
                           "torchscript:PATH", metavar="BACKEND")
    excluded_classes: tuple = option(DEFAULT_EXCLUDED, "ADE20K class names never counted as change", flag="--exclude",
                                     metavar="NAME,NAME,...")
    radius_px: float = option(50.0, "detected test: search radius of the other image's keypoints", unit="px")
    descriptor_factor: float = option(1.2, "detected test: unchanged below this times the pair's median "
                                      "nearest-neighbour descriptor distance")
    min_depth_m: float = option(3.0, "map keypoints whose 3D point is closer to the camera are ignored; 0: off",
                                unit="m", needs_map=True)
    # A change seen only in the other image (new texture on a blank wall) has no keypoints here.
    cross_votes: bool = option(True, "the other image's keypoints, warped, vote in this image's segments too")
    combine_sides: bool = option(True, "each side's mask also takes the other side's, warped")
    # Chosen on the hard preset's seed 0 (benchmarks/README.md, "The hard preset, continued").
    min_segment_votes: int = option(10, "votes a segment needs before it can change", flag="--min-votes")
    segment_change_ratio: float = option(0.7, "share of a segment's votes that must be changed",
                                         flag="--segment-ratio")
    # Clouds, glare and power lines give a sky a few changed keypoints over a wide segment.
    segment_min_density: float = option(0.0, "a segment is judged only when its votes per pixel are at least this "
                                        "share of the image's (over the segments with votes); 0: off")
    # Without 3D points or semantics (compare), votes smoothed over a few pixels decide better
    # than the segment's own counts (benchmarks/README.md, "Issue 36").
    vote_blur_px: float = option(0.0, "segments judged by the changed share of the votes smoothed by a Gaussian of "
                                 "this sigma, averaged over the segment's pixels (0 where the smoothed votes are "
                                 "sparser than --segment-min-density times the image's); 0: by the segment's "
                                 "own votes", unit="px")
    segment_scales: tuple = option((), "with --vote-blur-px: the smoothed share is also averaged over the image's "
                                   "Felzenszwalb segments at these scales (smallest segment: the scale, px), "
                                   "and the means' mean decides", metavar="SCALE,SCALE,...")
    min_blob_px: int = option(400, "changed regions smaller than this are dropped", unit="px")
    max_hole_px: int = option(2000, "holes smaller than this in a changed region are filled", unit="px")
    disk_radius_px: int = option(20, "radius of the disk a changed keypoint marks without segments", unit="px")
    match: str = option("guided", "how a keypoint is found unchanged: guided (its descriptor at the frame H "
                        "transfers it to), detected (the paper's: the other image's keypoints nearby) or both",
                        choices=MATCH_TESTS)
    guided_quantile: float = option(0.1, "guided test: unchanged below this quantile of the distances to unrelated "
                                    "positions")
    # detect needs no search: its pairs are aligned and map keypoints placed by their 3D points;
    # compare aligns two photos by one homography and searches (compare.COMPARE_DEFAULTS).
    guided_search_px: float = option(0.0, "guided test: also try 8 positions this far around the transferred one; "
                                     "0: off", unit="px")
    guided_min_size_px: float = option(4.0, "guided test: a keypoint's frame is at least this wide", unit="px")
    # 0.5 takes a quarter less time than 0 at the same F1 (benchmarks/README.md).
    guided_octave_shift: float = option(0.5, "guided test: descriptors sampled in the pyramid octave of a scale "
                                        "this many octaves larger (0-1; larger is faster and coarser)",
                                        unit="octaves")
    # A shadow, an exposure or a colour cast changes brightness, not structure.
    structure_ncc: float = option(0.4, "a changed segment that correlates this much with the other image (NCC of "
                                  "blurred grey levels) is unchanged; 0: off")
    structure_blur_px: float = option(2.0, "same-structure test: sigma of the blur", unit="px")
    structure_min_std: float = option(4.0, "same-structure test: flatter segments are not judged",
                                      unit="grey levels")
    # H is one plane; kiosks, signs and poles stand in front of it.
    parallax: bool = option(True, "map keypoints go where the query's VPS pose projects their 3D points "
                            "(shifted by the pair's median offset from H), not where H takes them", needs_map=True)
    query_parallax: bool = option(True, "with parallax, query keypoints move by the median parallax error of "
                                  "the map keypoints around them", needs_map=True)
    query_parallax_px: float = option(20.0, "radius of those map keypoints", unit="px", needs_map=True)
    skip_occluded: bool = option(True, "keypoints where the other image shows an occluder (car, tree, person) "
                                 "are ignored")
    # A pair the change broke is the strongest evidence of all (pose_probe.py).
    probe_rejected: bool = option(True, "pairs align rejected vote too: map keypoints projected by the query's VPS "
                                  "pose and tested there", needs_map=True)
    probe_search_px: float = option(24.0, "rejected pairs: descriptor matches within this of the projections "
                                    "correct the pose", unit="px", needs_map=True)
    probe_min_matches: int = option(10, "rejected pairs: matches needed for that correction", needs_map=True)
    probe_guided_search_px: float = option(4.0, "rejected pairs: the guided test's search step", unit="px",
                                           needs_map=True)
    probe_segment_ratio: float = option(0.45, "rejected pairs: share of a segment's votes that must be changed for "
                                        "the segment to change", needs_map=True)
    probe_margin_px: float = option(16.0, "rejected pairs: projections this close to the query's border are not "
                                    "judged", unit="px", needs_map=True)
    probe_max_distance_m: float = option(1.0, "rejected pairs are probed only when their camera centres are at most "
                                         "this far apart (the paper's gates)", unit="m", needs_map=True)
    probe_max_angle_deg: float = option(float(np.degrees(0.2)), "and their optical axes at most this far apart",
                                        unit="degrees", needs_map=True)
    # A pair seen from further round is rejected for that alone, and SIFT does not carry across it.
    probe_max_view_angle_deg: float = option(20.0, "rejected pairs: map points whose viewing rays from the two "
                                             "cameras are further apart are not judged", unit="degrees", needs_map=True)
    # The pixel options above were tuned on 640 to 1024 pixel photos (working_size.py).
    working_size: int = option(1024, "images longer than this are judged at this size, their masks given back at "
                               "theirs; the pixel options are in its pixels; 0: every image at its own size",
                               unit="px")
    superpixels: SuperpixelOptions = option(help="superpixel parameters", factory=SuperpixelOptions)
    write_batch: int = option(32, "results written per transaction", runtime=True)
    batch_size: int = option(8, "images per TorchScript forward pass", runtime=True)

    def check(self):
        self.semantics, self.segments = resolved_spec(self.semantics), resolved_spec(self.segments)
        self.excluded_classes = tuple(self.excluded_classes)  # a TOML list, or a comma list's tuple
        excluded_ids(self.excluded_classes)
        self.require("radius_px", self.radius_px > 0, "must be positive")
        self.require("descriptor_factor", self.descriptor_factor > 0, "must be positive")
        self.require("min_depth_m", self.min_depth_m >= 0, "must be at least 0")
        self.require("min_segment_votes", self.min_segment_votes >= 1, "must be at least 1")
        self.require("segment_change_ratio", 0 <= self.segment_change_ratio < 1, "must be in [0, 1)")
        self.require("segment_min_density", self.segment_min_density >= 0, "must be at least 0")
        self.require("vote_blur_px", self.vote_blur_px >= 0, "must be at least 0 (0: off)")
        try:
            self.segment_scales = tuple(float(v) for v in self.segment_scales)
        except (TypeError, ValueError):
            self.require("segment_scales", False, "must be numbers, e.g. 100,1600")
        self.require("segment_scales", all(v > 0 for v in self.segment_scales), "must be positive")
        self.require("batch_size", self.batch_size >= 1, "must be at least 1")
        self.require("working_size", self.working_size == 0 or self.working_size >= 64, "must be 0 or at least 64")
        self.require("probe_search_px", self.probe_search_px > 0, "must be positive")
        self.require("probe_min_matches", self.probe_min_matches >= 1, "must be at least 1")
        self.require("probe_guided_search_px", self.probe_guided_search_px >= 0, "must be at least 0")
        self.require("probe_margin_px", self.probe_margin_px >= 0, "must be at least 0")
        self.require("probe_max_distance_m", self.probe_max_distance_m >= 0, "must be at least 0")
        self.require("probe_max_angle_deg", 0 <= self.probe_max_angle_deg <= 180, "must be in [0, 180]")
        self.require("probe_max_view_angle_deg", 0 < self.probe_max_view_angle_deg <= 180, "must be in (0, 180]")
        self.require("probe_segment_ratio", 0 <= self.probe_segment_ratio < 1, "must be in [0, 1)")
        if isinstance(self.superpixels, dict):  # from a TOML table
            self.superpixels = SuperpixelOptions(**self.superpixels)
        self.require("match", self.match in MATCH_TESTS, f"must be one of {', '.join(MATCH_TESTS)}")
        self.require("guided_quantile", 0 < self.guided_quantile < 1, "must be in (0, 1)")
        self.require("guided_search_px", self.guided_search_px >= 0, "must be at least 0 (0: no search)")
        self.require("guided_octave_shift", 0 <= self.guided_octave_shift <= 1, "must be in [0, 1]")
        self.require("structure_ncc", 0 <= self.structure_ncc < 1, "must be in [0, 1)")


@dataclass
class SideInputs:
    """One image of a pair: keypoints in its pixels, their data and the image's segmentations."""
    kp: np.ndarray  # (N, 2) float64 pixel coordinates (COLMAP convention, centre of pixel 0 at 0.5)
    desc: np.ndarray  # (N, 128) uint8 SIFT descriptors
    has_3d: np.ndarray  # (N,) bool: the keypoint observes a 3D point (all True for queries)
    depth: np.ndarray  # (N,) float64 depth of that point in this camera, metres (inf if none)
    labels: np.ndarray | None  # (h, w) ADE20K ids, or None without semantics
    segments: np.ndarray | None  # (h, w) int32 segment ids, or None
    size: tuple  # (w, h)
    gray: np.ndarray | None = None  # (h, w) uint8 grey image for the guided test, or None (test off)
    frames: np.ndarray | None = None  # (N, 2) keypoint scale (px) and orientation (rad), or None
    lens: Lens | None = None  # the camera's distortion, or None for a pinhole camera
    xyz: np.ndarray | None = None  # (N, 3) world points of the keypoints (NaN where none), map images
    project: object = None  # world points (K, 3) -> (K, 2) pixels (inf behind) by the VPS pose, queries
    # The guided test's OpenCV SIFT descriptors of this image's keypoints at their own frames
    # ((N, 128) float32, valid where described): the same in every pair, and a map image's
    # inputs are kept across its pairs (DetectWorker).
    own_desc: np.ndarray | None = None
    described: np.ndarray | None = None
    # (w, h) of the photo when the side is judged at a working size (working_size.py): kp, size,
    # frames, rasters, lens and project are then the working frame's. None: the photo's own.
    photo_size: tuple | None = None
    # (h, w) int32 segmentations at DetectOptions.segment_scales, from the same (working) image.
    more_segments: tuple = ()
    centre: np.ndarray | None = None  # (3,) the camera's centre, world (map images)
