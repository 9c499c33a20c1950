"""Build the sample street dataset: render the traversals, make the COLMAP map workspace
(SIFT features, verified matches, points triangulated with the known poses) and write the
ground truth. ``build_dataset`` is what ``colmap-cd synth`` runs; the layout it writes is
documented in sample_reconstructions/README.md.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from colmap_cd.colmap.outputs import check_output_folder, folder_written_atomically
from colmap_cd.errors import InputError
from colmap_cd.formats import write_intrinsics, write_poses
from colmap_cd.kernel.segmentation.ade20k import ADE20K_ID
from colmap_cd.options import Options, option, progress_option, workers_option
from colmap_cd.stages.executors import LocalExecutor, WorkerState
from colmap_cd.tools.synth import cameras as cams
from colmap_cd.tools.synth.render import pixel_rays, ray_cast, shade, sun_visibility
from colmap_cd.tools.synth.scene import BLOCK_M, NUISANCE_LABELS, PRESETS, REBUILT, SIZES, Scene, build_scene
from colmap_cd.tools.synth.timeline import make_timeline, split_into_batches

log = logging.getLogger(__name__)

SKY_LABEL = ADE20K_ID["sky"]
HOT_SPOTS = ((8.0, "L"), (16.0, "R"), (24.0, "L"), (32.0, "R"), (40.0, "L"), (4.0, "R"))
QUERIES_PER_HOT_SPOT = 22
LOCALIZATION_PER_BLOCK = 12
MATCH_RADIUS_M = 8.0
PATCH_CONTENT_STEP = 100_000


@dataclass
class SynthTarget(Options):
    output: Path = option(help="folder to build it in", positional=True, metavar="DIR")


@dataclass
class SynthOptions(Options):
    seed: int = option(0, "random seed of the scene, its changes and queries")
    size: str = option("small", "street length", choices=tuple(SIZES))
    preset: str = option("default", "hard: cast shadows that move between t0 and t1, a harsher light, each query's "
                         "own phone camera, exposure, white balance, motion blur and JPEG quality, and a "
                         "SIMPLE_RADIAL map camera (k1 -0.08)", choices=PRESETS)
    map_k1: float | None = option(None, "radial distortion of the map camera: SIMPLE_RADIAL with this k1 (e.g. "
                                  "-0.12, barrel); 0 keeps SIMPLE_PINHOLE; none: 0, or -0.08 with --preset hard. "
                                  "Queries stay pinhole", metavar="K1")
    rebuilt: str = option("facade", "how the rebuilt facade is rebuilt: facade (a new front of the same kind, floors "
                          "where they were) or modern (glass and panels, nothing where it was)", choices=REBUILT)
    batches: int = option(0, "the queries arrive in N batches (batches/001 ..., each a watch inbox batch) while the "
                          "changes happen: some from the first batch, some later, one undone; gt/batches/NNN/ has "
                          "each batch's points3D_state.txt; 0: one queries/ batch after every change", metavar="N")
    num_workers: int = workers_option()
    overwrite: bool = option(False, "replace an existing output folder")
    progress: bool = progress_option()


def _content(layer, quads, time: int, active: frozenset | None = None) -> np.ndarray:
    """(H, W) int64 id of what a static layer shows: quad index + 1, and at t1 a patch offset
    where the pixel lies inside a patch whose texture changed (of a change in ``active``, None:
    every change). 0 is sky."""
    content = layer.quad_index.astype(np.int64) + 1
    if time == 1:
        for qi in np.unique(layer.quad_index):
            if qi < 0:
                continue
            for p in quads[qi].patches:
                if active is not None and p.patch_id not in active:
                    continue
                inside = ((layer.quad_index == qi) & (layer.s >= p.s0) & (layer.s <= p.s1)
                          & (layer.q >= p.q0) & (layer.q <= p.q1))
                content[inside] += PATCH_CONTENT_STEP * p.patch_id
    return content


def _change_ids(static0, static1, content1: np.ndarray, quads) -> np.ndarray:
    """(H, W) int64: the change each pixel's content comes from where time 1 shows an added
    quad or a changed patch, or time 0 a removed quad; 0 elsewhere."""
    quad_change = np.array([q.change_id for q in quads] + [0], np.int64)  # index -1: sky
    ids = content1 // PATCH_CONTENT_STEP
    ids = np.where(quad_change[static0.quad_index] > 0, quad_change[static0.quad_index], ids)
    return np.where(quad_change[static1.quad_index] > 0, quad_change[static1.quad_index], ids)


HARD_MAP_K1 = -0.08  # the hard preset's map camera: SIMPLE_RADIAL, mild barrel distortion


def _sky(rays_world: np.ndarray, ill) -> np.ndarray:
    elevation = rays_world[..., 2] / np.linalg.norm(rays_world, axis=-1)
    w = np.clip(elevation * 2.5, 0, 1)[..., None]
    return (1 - w) * ill.sky_horizon_bgr + w * ill.sky_top_bgr


def render_view(view: cams.View, scene: Scene, noise_seed: int):
    """Render one view. Returns (BGR uint8 image, ADE20K label map uint8, GT change mask
    uint8 0/255, change ids uint16): change is where the static structure seen at t0 and at t1
    (with the view's changes in effect) differs, except where the view's own render shows a
    nuisance class (sky, cars, trees, road, pavement); the change ids say which change each
    changed pixel shows (0 elsewhere)."""
    active = view.active
    K, lens = cams.intrinsics_matrix(view.camera), cams.camera_lens(view.camera)
    w, h = view.camera["width"], view.camera["height"]
    rays = pixel_rays(K, w, h, lens)
    full, static0, static1 = ray_cast(
        scene.quads, [scene.members(view.time, False, active), scene.members(0, True), scene.members(1, True, active)],
        scene.alphas, K, view.R, view.t, w, h, rays, lens)
    ill = scene.illumination[view.time]
    sky = _sky(rays @ view.R.astype(np.float32), ill)
    lit = shadow_shading = None
    if scene.shadows:
        depth = np.where(full.quad_index >= 0, full.depth, 0.0)
        world = ((rays * depth[..., None]).reshape(-1, 3) - view.t) @ view.R  # R^T (p_cam - t)
        lit = sun_visibility(world, full.quad_index.ravel(), scene.quads, scene.members(view.time, False, active),
                             scene.alphas, ill.sun).reshape(h, w)
        lit = cv2.GaussianBlur(lit, (0, 0), 0.8)  # a soft penumbra, and no aliased shadow edges
        shadow_shading = scene.shading(view.time, in_shadow=True)
    linear = shade(full, scene.quads, scene.textures_at(view.time, active), scene.shading(view.time), sky, lit,
                   shadow_shading)
    img = 255.0 * np.power(np.clip(linear / 255.0, 0, 1), ill.gamma) * ill.exposure * view.exposure
    img = img * np.asarray(view.white_balance, np.float32)
    if view.blur_px > 0:
        img = _motion_blur(img.astype(np.float32), view.blur_px, view.blur_angle_rad)
    rng = np.random.default_rng(noise_seed)
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.5) + rng.normal(0, 2.0, img.shape)
    img = np.clip(img, 0, 255).astype(np.uint8)

    labels_of_quads = np.array([q.label for q in scene.quads] + [SKY_LABEL], np.uint8)
    labels = labels_of_quads[full.quad_index]  # index -1 picks the sky entry
    content1 = _content(static1, scene.quads, 1, active)
    changed = (_content(static0, scene.quads, 0) != content1) & ~np.isin(labels, list(NUISANCE_LABELS))
    mask = np.where(changed, 255, 0).astype(np.uint8)
    ids = np.where(changed, _change_ids(static0, static1, content1, scene.quads), 0).astype(np.uint16)
    return img, labels, mask, ids


def _motion_blur(img: np.ndarray, length_px: float, angle_rad: float) -> np.ndarray:
    """A linear motion blur of ``length_px`` along ``angle_rad`` (a hand moving during exposure)."""
    size = int(np.ceil(length_px)) | 1
    kernel = np.zeros((size, size), np.float32)
    c = size // 2
    d = np.array([np.cos(angle_rad), np.sin(angle_rad)]) * length_px / 2
    cv2.line(kernel, (round(c - d[0]), round(c - d[1])), (round(c + d[0]), round(c + d[1])), 1.0, 1, cv2.LINE_AA)
    return cv2.filter2D(img, -1, kernel / kernel.sum(), borderType=cv2.BORDER_REFLECT)


class _SceneWorker(WorkerState):
    """What a render worker keeps: the scene (inherited through fork by the local pool)."""

    def __init__(self, scene: Scene):
        self.scene = scene


def _render_task(worker: _SceneWorker, job):
    """One work unit: (view, image path, label path, mask path, change ids path or None, noise
    seed) -> the view's name."""
    view, out_image, out_label, out_mask, out_ids, noise_seed = job
    img, labels, mask, ids = render_view(view, worker.scene, noise_seed)
    written = [(out_image, img), (out_label, labels), (out_mask, mask)] + ([(out_ids, ids)] if out_ids else [])
    for path, data in written:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        params = [cv2.IMWRITE_JPEG_QUALITY, view.jpeg_quality] if str(path).endswith(".jpg") else []
        if not cv2.imwrite(str(path), data, params):
            raise OSError(f"could not write {path}")
    return view.name


def _label_name(image_name: str) -> str:
    return str(Path(image_name).with_suffix(".png"))


def _render_all(scene, jobs, num_workers, progress, desc):
    """Render every job on the stages' local executor."""
    for _ in LocalExecutor(num_workers).map(jobs, _render_task, partial(_SceneWorker, scene), progress, unit="image",
                                            desc=desc, chunksize=1):
        pass


def _hot_indices(maps: list[cams.View], num_blocks: int) -> list[int]:
    index = {m.name: i for i, m in enumerate(maps)}
    per_block = int(BLOCK_M / cams.CAMERA_SPACING_M)
    out = []
    for block in range(num_blocks):
        for x, side in HOT_SPOTS:
            i = block * per_block + int(x / cams.CAMERA_SPACING_M)
            out.append(index[f"map_{i:04d}_{side}.jpg"])
    return out


def _map_pairs(maps: list[cams.View]) -> list[tuple[str, str]]:
    """Map image pairs to match: same side of the street, centres within MATCH_RADIUS_M."""
    pairs = []
    for i, a in enumerate(maps):
        for b in maps[i + 1:]:
            if (np.linalg.norm(a.centre - b.centre) <= MATCH_RADIUS_M
                    and float(a.axis @ b.axis) > np.cos(np.radians(60))):
                pairs.append((a.name, b.name))
    return pairs


def _colmap_map(map_dir: Path, maps: list[cams.View], seed: int) -> dict:
    """Extract SIFT, match the spatial pairs, verify them and triangulate with known poses.
    RANSAC and triangulation are seeded and every step runs on one thread, so that a seed gives
    the same model: on two threads, a build on a loaded machine once kept 26 points fewer from
    the same rendered images (one thread writes the same rows as two on a quiet one)."""
    pycolmap.set_random_seed(seed)
    db_path = map_dir / "database.db"
    image_dir = map_dir / "images"
    cam = maps[0].camera
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = cam["model"]
    reader.camera_params = ",".join(f"{p:g}" for p in cam["params"])
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = 1
    # Importing first, in order, fixes the image ids (threaded extraction inserts in any order).
    pycolmap.Database.open(str(db_path)).close()  # creates COLMAP's schema
    pycolmap.import_images(db_path, image_dir, camera_mode=pycolmap.CameraMode.SINGLE,
                           image_names=[m.name for m in maps], options=reader)
    pycolmap.extract_features(db_path, image_dir, image_names=[m.name for m in maps],
                              camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    pairs_path = map_dir / "pairs.txt"
    pairs = _map_pairs(maps)
    pairs_path.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = 1
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = seed
    pycolmap.match_image_pairs(db_path, matching_options=matching,
                               pairing_options=pycolmap.ImportedPairingOptions(
                                   match_list_path=str(pairs_path)),
                               verification_options=verification, device=pycolmap.Device.cpu)
    pairs_path.unlink()

    db = pycolmap.Database.open(str(db_path))
    try:
        camera = db.read_all_cameras()[0]
        rec = pycolmap.Reconstruction()
        rec.add_camera_with_trivial_rig(camera)
        by_name = {img.name: img for img in db.read_all_images()}
        for m in maps:
            dbimg = by_name[m.name]
            keypoints = db.read_keypoints(dbimg.image_id)[:, :2].astype(np.float64)
            image = pycolmap.Image(name=m.name, keypoints=keypoints, camera_id=camera.camera_id,
                                   image_id=dbimg.image_id)
            rec.add_image_with_trivial_frame(
                image, pycolmap.Rigid3d(pycolmap.Rotation3d(m.R), m.t.reshape(3, 1)))
        verified = [g.inlier_matches.shape[0] for _, g in zip(*db.read_two_view_geometries())
                    ] if hasattr(db, "read_two_view_geometries") else []
    finally:
        db.close()
    sparse = map_dir / "sparse" / "0"
    sparse.mkdir(parents=True, exist_ok=True)
    options = pycolmap.IncrementalPipelineOptions()
    # Ceres sums the bundle adjustment's cost over threads in whatever order they finish.
    options.num_threads = 1
    options.random_seed = seed
    options.mapper.random_seed = seed
    options.triangulation.random_seed = seed
    rec = pycolmap.triangulate_points(rec, db_path, image_dir, sparse, options=options)
    rec.write(sparse)
    return {"pairs_matched": len(pairs), "verified_matches": verified, "reconstruction": rec}


@dataclass
class _Observations:
    """What every observation of the map's 3D points shows (flat over the points' tracks)."""

    point_ids: np.ndarray  # (P,) int64
    point: np.ndarray  # (O,) int64 index into point_ids of each observation
    shows: np.ndarray  # (O,) int64 -1 a nuisance class, else the change id at its keypoint (0 none)


def _observations(rec: pycolmap.Reconstruction, gt_dir: Path) -> _Observations:
    """Read the map images' labels and change ids at every observation's keypoint."""
    cache = {}
    point_ids, point, shows = sorted(rec.points3D), [], []
    for k, pid in enumerate(point_ids):
        for el in rec.points3D[pid].track.elements:
            image = rec.images[el.image_id]
            if image.name not in cache:
                cache[image.name] = (
                    cv2.imread(str(gt_dir / "semantics" / _label_name(image.name)), cv2.IMREAD_UNCHANGED),
                    cv2.imread(str(gt_dir / "change_ids" / _label_name(image.name)), cv2.IMREAD_UNCHANGED))
            labels, ids = cache[image.name]
            x, y = image.points2D[el.point2D_idx].xy
            col = int(np.clip(np.floor(x), 0, labels.shape[1] - 1))
            row = int(np.clip(np.floor(y), 0, labels.shape[0] - 1))
            point.append(k)
            shows.append(-1 if labels[row, col] in NUISANCE_LABELS else int(ids[row, col]))
    return _Observations(np.array(point_ids, np.int64), np.array(point, np.int64), np.array(shows, np.int64))


def _point_states(obs: _Observations, active: frozenset | None = None) -> dict[int, dict]:
    """Ground-truth state of every 3D point with the ``active`` changes in effect (None: every
    change): an observation is a nuisance when the map image shows a nuisance class there,
    changed when it shows a change in effect; a point takes its observations' majority."""
    in_effect = obs.shows > 0
    if active is not None:
        lut = np.zeros(max(int(obs.shows.max(initial=0)), max(active, default=0)) + 1, bool)
        lut[list(active)] = True
        in_effect &= lut[np.maximum(obs.shows, 0)]
    size = len(obs.point_ids)
    changed = np.bincount(obs.point, in_effect, size).astype(np.int64)
    nuisance = np.bincount(obs.point, obs.shows < 0, size).astype(np.int64)
    unchanged = np.bincount(obs.point, minlength=size) - changed - nuisance
    states = {}
    for pid, c, u, n in zip(obs.point_ids.tolist(), changed.tolist(), unchanged.tolist(), nuisance.tolist()):
        if n * 2 > c + u + n:
            state = "nuisance"
        elif c * 2 >= c + u and c > 0:
            state = "changed"
        else:
            state = "unchanged"
        states[pid] = dict(state=state, changed=c, unchanged=u, nuisance=n)
    return states


def _write_point_states(path: Path, states: dict[int, dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        f.write("# point3D_id state votes_changed votes_unchanged votes_nuisance\n")
        for pid in sorted(states):
            s = states[pid]
            f.write(f"{pid} {s['state']} {s['changed']} {s['unchanged']} {s['nuisance']}\n")


def write_model_truth(model: pycolmap.Reconstruction, gt_dir: Path, path: Path) -> None:
    """points3D_state.txt of another model of the street's map images (synth/variants.py's),
    from the street's label maps (``gt_dir``) as its own map's: every change in effect."""
    _write_point_states(path, _point_states(_observations(model, gt_dir)))


def build_dataset(out: Path, options: SynthOptions) -> dict:
    """Build the dataset into ``out`` (written beside it and swapped in whole)."""
    out = Path(out)
    if options.size not in SIZES:
        raise InputError(f"unknown size {options.size!r}; choose from {', '.join(SIZES)}")
    if options.preset not in PRESETS:
        raise InputError(f"unknown preset {options.preset!r}; choose from {', '.join(PRESETS)}")
    out.parent.mkdir(parents=True, exist_ok=True)
    check_output_folder(out, options.overwrite)
    started = time.time()
    num_workers = options.num_workers or os.cpu_count() or 1
    map_k1 = options.map_k1 if options.map_k1 is not None else (HARD_MAP_K1 if options.preset == "hard" else 0.0)
    if not -0.5 <= map_k1 <= 0.5:
        raise InputError(f"--map-k1 {map_k1:g}: choose a mild distortion in [-0.5, 0.5]")
    if options.rebuilt not in REBUILT:
        raise InputError(f"unknown rebuilt facade {options.rebuilt!r}; choose from {', '.join(REBUILT)}")
    if options.batches == 1 or options.batches < 0:
        raise InputError(f"--batches {options.batches}: 0 (one batch after every change) or at least 2")
    scene = build_scene(options.seed, options.size, options.preset, options.rebuilt)
    rng = np.random.default_rng([options.seed, 1])
    maps = cams.map_views(scene, rng, cams.map_camera(map_k1))
    hot = _hot_indices(maps, scene.num_blocks)
    queries = cams.query_views(scene, maps, hot, QUERIES_PER_HOT_SPOT, rng)
    vps = [cams.vps_pose(q, rng) for q in queries]
    locs = cams.localization_views(scene, LOCALIZATION_PER_BLOCK * scene.num_blocks, rng)
    if options.preset == "hard":
        # Their own stream: the poses stay those of the default preset with the same seed.
        phones = np.random.default_rng([options.seed, 2])
        queries = [cams.with_phone_nuisances(q, phones) for q in queries]
        locs = [cams.with_phone_nuisances(v, phones) for v in locs]
    timeline = query_batch = None
    query_folders = ["queries"] * len(queries)
    if options.batches:
        timeline = make_timeline(scene.changes, options.batches, options.seed, len(scene.changes) // scene.num_blocks)
        query_batch = split_into_batches(len(queries), options.batches, options.seed)
        queries = [replace(q, active=timeline.active_at(b)) for q, b in zip(queries, query_batch.tolist())]
        query_folders = [f"batches/{b:03d}" for b in query_batch.tolist()]
        locs = [replace(v, active=timeline.active_at(options.batches)) for v in locs]  # after the last batch

    with folder_written_atomically(out, options.overwrite) as tmp:
        gt = tmp / "gt"
        jobs = []
        for folders, views in ((["map"] * len(maps), maps), (query_folders, queries),
                               (["localization"] * len(locs), locs)):
            for folder, v in zip(folders, views):
                ids = gt / "change_ids" / _label_name(v.name) if v.time == 0 else None
                jobs.append((v, tmp / folder / "images" / v.name, gt / "semantics" / _label_name(v.name),
                             gt / "change_masks" / _label_name(v.name), ids, [options.seed, len(jobs)]))
        _render_all(scene, jobs, num_workers, options.progress, "render")
        log.info("running COLMAP feature extraction, matching and triangulation")
        colmap = _colmap_map(tmp / "map", maps, options.seed)
        rec = colmap["reconstruction"]

        for folder in sorted(set(query_folders)):
            members = [k for k, f in enumerate(query_folders) if f == folder]
            write_poses(tmp / folder / "poses.txt", [(queries[k].name, *vps[k]) for k in members])
            write_intrinsics(tmp / folder / "intrinsics.txt", [(queries[k].name, queries[k].camera) for k in members])
        write_poses(gt / "queries_poses_true.txt", [(q.name, q.R, q.t) for q in queries])
        write_poses(tmp / "localization" / "poses_true.txt", [(v.name, v.R, v.t) for v in locs])
        write_intrinsics(tmp / "localization" / "intrinsics.txt", [(v.name, v.camera) for v in locs])

        observations = _observations(rec, gt)
        states = _point_states(observations)
        _write_point_states(gt / "points3D_state.txt", states)
        if timeline:
            for b in range(1, options.batches + 1):
                _write_point_states(gt / "batches" / f"{b:03d}" / "points3D_state.txt",
                                    _point_states(observations, timeline.active_at(b)))
            (gt / "timeline.json").write_text(json.dumps(dict(timeline.as_dict(scene.changes), batch_of_query={
                q.name: int(b) for q, b in zip(queries, query_batch)}), indent=1))
        counts = {k: sum(1 for s in states.values() if s["state"] == k)
                  for k in ("changed", "unchanged", "nuisance")}
        verified = colmap["verified_matches"]
        summary = {
            "seed": options.seed, "size": options.size, "preset": options.preset, "rebuilt": options.rebuilt,
            "map_camera": {"model": maps[0].camera["model"], "params": list(maps[0].camera["params"])},
            "num_map_images": len(maps), "num_queries": len(queries), "num_batches": options.batches,
            "num_localization_images": len(locs),
            "num_hot_map_images": len(hot),
            "hot_map_images": [maps[i].name for i in hot],
            "num_points3D": rec.num_points3D(), "points3D_state_counts": counts,
            "map_pairs_matched": colmap["pairs_matched"],
            "map_pairs_verified": int(sum(1 for v in verified if v > 0)),
            "median_verified_matches_per_map_pair": float(np.median(verified)) if verified else 0.0,
            "build_seconds": round(time.time() - started, 1),
        }
        (gt / "changes.json").write_text(json.dumps({
            "changes": [vars(c) for c in scene.changes],
            "nuisance_labels": sorted(int(n) for n in NUISANCE_LABELS),
            "query_sources": {q.name: q.source for q in queries},
        }, indent=1))
        (tmp / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary
