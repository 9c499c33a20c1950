"""Real photographs (Strecha et al.'s castle-P30 and fountain-P11) through the whole pipeline,
with the defaults, against a planted change with exact ground truth (issue 24).

    python benchmarks/real_photos.py [--sets castle-P30 fountain-P11] [--data DIR] [--work DIR]
        [--query-every 3] [--config FILE.toml] [--map-variant sift|folder]

For each set (``--data``: ../shared/data/strecha_dev beside the repository, or $STRECHA_DEV),
as a user with COLMAP's command line would:

1. **The map**: every photo but each ``--query-every``-th, built by Debian's COLMAP 3.8
   (``feature_extractor`` with one SIMPLE_RADIAL camera, ``exhaustive_matcher``, ``mapper``),
   aligned to the photos' true camera centres (``model_aligner --ref_is_gps 0``, metres), then
   ``colmap-cd init --upgrade`` and ``describe``.
2. **The queries**: the other photos, localised by ``colmap-cd localize`` with their true
   pinhole intrinsics: these are the VPS poses (their error against the true poses is printed).
3. **A planted change**: a poster on the plane of the map's points that the most queries see
   (RANSAC), upright in the cameras' frame, rendered into every query through its true camera.
   A map point within 5 cm of the plane and inside the poster is changed; within 10 % of the
   poster's size outside it, or inside its prism off the plane, nuisance; a point most of whose
   observations lie on a vehicle that moves between the map photos (castle-P30's tractor, boxes
   drawn by hand in ``annotations/<set>_tractor.txt``) nuisance, as the streets' moved cars;
   every other point unchanged (``gt/points3D_state.txt``). The row gives the precision with
   those points counted unchanged too.
4. **A parked car**, for the unchanged batch: the side of a car in front of the wall beside the
   poster, in one query only (a transient object, not a change of the map).
5. ``colmap-cd run`` on the batch with the posters and, in a copy of the map workspace, on the
   same queries unchanged but for the car; ``evaluate points`` on the first; on the second, the
   share of the scored points marked changed and of the map points the car hides in its query.

Prints one row per set: photos (map / queries), the VPS poses' median error, pairs selected and
aligned, changed-point precision, recall and F1, the share of points marked on the unchanged
photos and of the points behind the car, the time of each step (the run's ingestion of the
queries (their SIFT and the start-up: the run's time less its stages'), align and detect apart) and the
run's peak memory (its largest process). ``--query-scale 3`` sends the queries at 3072 x 2049,
a phone's size, upscaled from the data set's photos (bicubic; the originals are not here):
the map stays at 1024 x 683. The work folder keeps every workspace (``--work``; a
temporary folder otherwise); ``--reuse`` keeps the maps it holds (``map_built``) and redoes the
rest, e.g. with another ``--config``. ``--map-variant folder`` gives colmap_cd the map as a model
folder (text) with its images and no database, as many exports ship: init writes its database
and its SIFT view (issue 33; results in real_photos_folder.json).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import cv2
import harness
import numpy as np
import pycolmap

from colmap_cd.colmap.workspace import Workspace
from colmap_cd.db.store import Store
from colmap_cd.formats import read_poses, write_intrinsics, write_poses
from colmap_cd.kernel.poses import quaternions_to_rotations
from colmap_cd.stages.evidence import point_changes
from colmap_cd.tools.evaluate import evaluate_points
from colmap_cd.tools.localize import pose_errors
from colmap_cd.tools.synth import textures
from colmap_cd.tools.synth.variants import model_folder

# The data set beside the repository (../shared/data/strecha_dev), or where $STRECHA_DEV says.
DATA = Path(os.environ.get("STRECHA_DEV", harness.SHARED_DATA / "strecha_dev"))
SIZE = (1024, 683)  # the photos' size in the data set
ORIGINAL_WIDTH = 3072
PLANE_TOLERANCE_M = 0.05
ANNOTATIONS = Path(__file__).resolve().parent / "annotations"


@dataclass
class TrueCamera:
    """A photo's ground-truth camera at the data set's 1024 x 683 size."""

    K: np.ndarray  # (3, 3)
    R: np.ndarray  # (3, 3) cam_from_world rotation
    t: np.ndarray  # (3,) cam_from_world translation
    centre: np.ndarray  # (3,) world

    def project(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) world points -> ((N, 2) pixels, (N,) depths)."""
        cam = xyz @ self.R.T + self.t
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = cam[:, :2] / cam[:, 2:3]
        return uv * [self.K[0, 0], self.K[1, 1]] + [self.K[0, 2], self.K[1, 2]], cam[:, 2]


def read_true_camera(path: Path) -> TrueCamera:
    """A Strecha ``.camera`` file: K, distortion, R (camera-to-world), C, size, at 3072 x 2048;
    K scaled to 1024 x 683 with the pixel-centre convention."""
    rows = [list(map(float, line.split())) for line in path.read_text().splitlines() if line.strip()]
    K, R_world_from_cam, C = np.array(rows[0:3]), np.array(rows[4:7]), np.array(rows[7])
    s = SIZE[0] / ORIGINAL_WIDTH
    K = K.copy()
    K[0, 0], K[1, 1] = K[0, 0] * s, K[1, 1] * s
    K[0, 2], K[1, 2] = (K[0, 2] + 0.5) * s - 0.5, (K[1, 2] + 0.5) * s - 0.5
    R = R_world_from_cam.T
    return TrueCamera(K, R, -R @ C, C)


def colmap(*args) -> None:
    proc = subprocess.run(["colmap", *map(str, args)], capture_output=True, text=True,
                          env={**os.environ, "QT_QPA_PLATFORM": "offscreen"})
    if proc.returncode != 0:
        raise RuntimeError(f"colmap {args[0]} failed: {proc.stderr[-1500:]}")


PEAK_MB: dict[str, float] = {}  # colmap-cd command -> the largest peak resident memory of one of its processes


def colmap_cd(*args) -> str:
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen([sys.executable, "-m", "colmap_cd.cli", *map(str, args)], stdout=out, stderr=err,
                                text=True)
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0), err.seek(0)
        if proc.returncode != 0:
            raise RuntimeError(f"colmap-cd {args[0]} failed: {err.read()[-1500:]}")
        PEAK_MB[str(args[0])] = max(PEAK_MB.get(str(args[0]), 0.0), usage.ru_maxrss / 1024)
        return out.read()


def build_map(root: Path, photos: Path, names: list[str], cameras: dict[str, TrueCamera]) -> float:
    """A COLMAP 3.8 map of ``names`` in root (images/ linked, database.db, sparse/0), aligned to
    the true camera centres, then colmap_cd's init and describe. Returns seconds."""
    started = time.perf_counter()
    (root / "images").mkdir(parents=True)
    for name in names:
        os.symlink(photos / name, root / "images" / name)
    db = root / "database.db"
    colmap("feature_extractor", "--database_path", db, "--image_path", root / "images",
           "--ImageReader.single_camera", 1, "--SiftExtraction.use_gpu", 0)
    colmap("exhaustive_matcher", "--database_path", db, "--SiftMatching.use_gpu", 0)
    (root / "unaligned").mkdir()
    colmap("mapper", "--database_path", db, "--image_path", root / "images", "--output_path", root / "unaligned")
    ref = root / "positions.txt"
    ref.write_text("".join(f"{n} {c[0]} {c[1]} {c[2]}\n" for n in names for c in [cameras[n].centre]))
    (root / "sparse" / "0").mkdir(parents=True)
    colmap("model_aligner", "--input_path", root / "unaligned" / "0", "--output_path", root / "sparse" / "0",
           "--ref_images_path", ref, "--ref_is_gps", 0, "--robust_alignment", 1,
           "--robust_alignment_max_error", 0.2)
    colmap_cd("init", root, "--upgrade", "--quiet")
    colmap_cd("describe", root, "--quiet")
    return time.perf_counter() - started


def fit_plane(xyz: np.ndarray, rng, iterations: int = 2000) -> tuple[np.ndarray, float, np.ndarray]:
    """RANSAC plane of (N, 3) points: (unit normal, offset d with n.x = d, inlier mask)."""
    best = np.zeros(len(xyz), bool)
    for _ in range(iterations):
        a, b, c = xyz[rng.choice(len(xyz), 3, replace=False)]
        n = np.cross(b - a, c - a)
        if np.linalg.norm(n) < 1e-9:
            continue
        n /= np.linalg.norm(n)
        inliers = np.abs(xyz @ n - n @ a) < PLANE_TOLERANCE_M
        if inliers.sum() > best.sum():
            best = inliers
    centre = xyz[best].mean(0)
    n = np.linalg.svd(xyz[best] - centre)[2][2]  # refit on the inliers
    return n, float(n @ centre), np.abs(xyz @ n - n @ centre) < PLANE_TOLERANCE_M


@dataclass
class Poster:
    corner: np.ndarray  # (3,) world position of the poster's top-left corner
    u: np.ndarray  # (3,) world vector along its width (metres)
    v: np.ndarray  # (3,) world vector down its height
    normal: np.ndarray  # (3,) unit
    texture: np.ndarray  # (h, w, 3) BGR

    def plane_coords(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, 3) world -> (s, t in poster units [0, 1], signed distance to its plane)."""
        rel = xyz - self.corner
        return (rel @ self.u / (self.u @ self.u), rel @ self.v / (self.v @ self.v), rel @ self.normal)

    def render(self, image: np.ndarray, camera: TrueCamera) -> tuple[np.ndarray, np.ndarray]:
        """The poster drawn into an image through its true camera: (image, change mask)."""
        h, w = self.texture.shape[:2]
        corners = np.array([self.corner, self.corner + self.u, self.corner + self.u + self.v, self.corner + self.v])
        uv, depth = camera.project(corners)
        mask = np.zeros(image.shape[:2], np.uint8)
        if (depth <= 0).any():
            return image, mask
        H = cv2.getPerspectiveTransform(np.float32([[0, 0], [w, 0], [w, h], [0, h]]), uv.astype(np.float32))
        size = (image.shape[1], image.shape[0])
        warped = cv2.warpPerspective(self.texture, H, size, flags=cv2.INTER_LINEAR)
        mask = cv2.warpPerspective(np.full((h, w), 255, np.uint8), H, size, flags=cv2.INTER_NEAREST)
        out = image.copy()
        out[mask > 0] = warped[mask > 0]
        return out, mask


def plant_poster(model: pycolmap.Reconstruction, queries: dict[str, TrueCamera], rng) -> Poster:
    """A poster on the plane of the map points the most queries see, at those points' centre,
    a quarter of their extent wide, upright in the queries' frame."""
    ids = np.array(sorted(model.points3D), np.int64)
    xyz = np.array([model.points3D[i].xyz for i in ids])
    seen = np.zeros(len(xyz), int)
    for cam in queries.values():
        uv, depth = cam.project(xyz)
        seen += (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < SIZE[0]) & (uv[:, 1] >= 0) & (uv[:, 1] < SIZE[1])
    common = xyz[seen >= max(2, int(0.5 * len(queries)))]
    normal, _, on_plane = fit_plane(common, rng)
    points = common[on_plane]
    down = np.mean([cam.R[1] for cam in queries.values()], axis=0)  # the cameras' image-down axis, world
    v_dir = down - (down @ normal) * normal
    v_dir /= np.linalg.norm(v_dir)
    u_dir = np.cross(normal, v_dir)
    s = (points - points.mean(0)) @ u_dir
    width = 0.25 * (np.percentile(s, 95) - np.percentile(s, 5))
    height = 1.4 * width
    centre = np.median(points, axis=0)
    texture = textures.poster(width, height, rng)
    return Poster(centre - 0.5 * width * u_dir - 0.5 * height * v_dir, width * u_dir, height * v_dir, normal, texture)


def plant_transient(poster: Poster, queries: dict[str, TrueCamera], rng) -> tuple[Poster, str] | None:
    """A parked car for one query only: the side of a car 1.5 posters wide, half its width in
    front of the poster's plane (towards the cameras), beside the poster at its lower edge, in
    the first query (by name) whose frame holds all of it. None when no query does."""
    centre = poster.corner + 0.5 * poster.u + 0.5 * poster.v
    width_m = 1.5 * np.linalg.norm(poster.u)
    height_m = 0.45 * width_m
    u_dir, v_dir = poster.u / np.linalg.norm(poster.u), poster.v / np.linalg.norm(poster.v)
    towards = poster.normal if np.mean([poster.normal @ (c.centre - centre) for c in queries.values()]) > 0 \
        else -poster.normal
    texture = textures.car(width_m, height_m, rng)
    for side in (-1, 1):
        middle = (centre + side * (0.5 * np.linalg.norm(poster.u) + 0.6 * width_m) * u_dir
                  + 0.5 * np.linalg.norm(poster.v) * v_dir + 0.5 * width_m * towards)
        car = Poster(middle - 0.5 * width_m * u_dir - 0.5 * height_m * v_dir, width_m * u_dir, height_m * v_dir,
                     towards, texture)
        corners = np.array([car.corner, car.corner + car.u, car.corner + car.u + car.v, car.corner + car.v])
        for name in sorted(queries):
            uv, depth = queries[name].project(corners)
            if (depth > 0).all() and (uv >= 0).all() and (uv[:, 0] < SIZE[0]).all() and (uv[:, 1] < SIZE[1]).all():
                return car, name
    return None


def hidden_points(model: pycolmap.Reconstruction, car: Poster, camera: TrueCamera) -> set[int]:
    """The map points the car hides in its query: inside its image there, farther than it."""
    ids = np.array(sorted(model.points3D), np.int64)
    xyz = np.array([model.points3D[i].xyz for i in ids])
    _, mask = car.render(np.zeros((SIZE[1], SIZE[0], 3), np.uint8), camera)
    uv, depth = camera.project(xyz)
    corners = np.array([car.corner, car.corner + car.u, car.corner + car.u + car.v, car.corner + car.v])
    inside = np.all(np.isfinite(uv), axis=1) & (depth > camera.project(corners)[1].max())
    inside &= (uv[:, 0] >= 0) & (uv[:, 0] < SIZE[0]) & (uv[:, 1] >= 0) & (uv[:, 1] < SIZE[1])
    rows, cols = uv[inside, 1].astype(int), uv[inside, 0].astype(int)
    inside[np.nonzero(inside)[0][mask[rows, cols] == 0]] = False
    return set(ids[inside].tolist())


def point_states(model: pycolmap.Reconstruction, poster: Poster) -> dict[int, str]:
    """changed: on the poster (within 5 cm of its plane); nuisance: within 10 % of its size
    around it, or in its prism off the plane; unchanged: the rest."""
    ids = np.array(sorted(model.points3D), np.int64)
    s, t, dist = poster.plane_coords(np.array([model.points3D[i].xyz for i in ids]))
    inside = (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)
    near = (s >= -0.1) & (s <= 1.1) & (t >= -0.1) & (t <= 1.1)
    states = np.where(inside & (np.abs(dist) < PLANE_TOLERANCE_M), "changed", np.where(near, "nuisance", "unchanged"))
    return dict(zip(ids.tolist(), states.tolist()))


def without_vehicle(model: pycolmap.Reconstruction, states: dict[int, str], vehicle: dict[str, tuple]
                    ) -> dict[int, str]:
    """``states`` with the unchanged points more than half of whose observations lie inside the
    ``vehicle``'s box of their photo (photo name -> x0, y0, x1, y1 pixels) made nuisance."""
    return {p: "nuisance" if s == "unchanged" and vehicle_share(model, model.points3D[p], vehicle) > 0.5 else s
            for p, s in states.items()}


def vehicle_share(model: pycolmap.Reconstruction, point: pycolmap.Point3D, vehicle: dict[str, tuple]) -> float:
    """The share of a point's observations inside the vehicle's box of their photo."""
    inside = 0
    for element in point.track.elements:
        image = model.images[element.image_id]
        x, y = image.points2D[element.point2D_idx].xy
        x0, y0, x1, y1 = vehicle.get(image.name, (0, 0, -1, -1))
        inside += x0 <= x <= x1 and y0 <= y <= y1
    return inside / point.track.length()


def read_vehicle(name: str) -> dict[str, tuple]:
    """The moving vehicle's boxes in a set's photos (``annotations/<set>_tractor.txt``: photo
    x0 y0 x1 y1 a line, pixels of the 1024 x 683 photos), none when the set has no such file."""
    path = ANNOTATIONS / f"{name}_tractor.txt"
    if not path.is_file():
        return {}
    lines = [line.split() for line in path.read_text().splitlines() if line.strip() and not line.startswith("#")]
    return {photo: tuple(map(float, box)) for photo, *box in lines}


def run_batch(ws_root: Path, images: Path, poses: Path, intrinsics: Path, batch: str, config: Path | None) -> float:
    started = time.perf_counter()
    colmap_cd("run", ws_root, "--images", images, "--poses", poses, "--intrinsics", intrinsics, "--batch", batch,
              "--quiet", *(["--config", config] if config else []))
    return time.perf_counter() - started


def stage_seconds(ws: Workspace, since: float) -> dict[str, float]:
    """Seconds of each stage run since ``since`` (a time.time()), the last of each."""
    with Store(ws.database, readonly=True) as store:
        return {r["stage"]: (datetime.fromisoformat(r["finished_at"]) - datetime.fromisoformat(r["started_at"]))
                .total_seconds() for r in store.runs()
                if r["status"] == "finished" and datetime.fromisoformat(r["started_at"]).timestamp() >= since - 1}


MAP_VARIANTS = ("sift", "folder")


def map_as(built: Path, out: Path, variant: str) -> None:
    """The built map at ``out``: as it is (``sift``), or its images and model as text without a
    database (``folder``), initialised (init writes the database and the map's SIFT view) and
    described."""
    if variant == "sift":
        shutil.copytree(built, out, symlinks=True)
        return
    model_folder(built, out, text=True)
    colmap_cd("init", out, "--quiet")
    colmap_cd("describe", out, "--quiet")  # as build_map's: the VPS (localize) retrieves by it


def one_set(data: Path, name: str, work: Path, query_every: int, config: Path | None, reuse: bool = False,
            subset: list[str] | None = None, query_scale: int = 1, variant: str = "sift") -> dict:
    """One set's row (see the module's docstring); ``subset``: only these photos of it;
    ``query_scale``: the queries are the photos upscaled this many times (bicubic); ``variant``
    (MAP_VARIANTS): the map as COLMAP built it, or as a model folder without a database."""
    photos = data / name / "images"
    names = sorted(p.name for p in photos.iterdir() if p.suffix == ".jpg" and (subset is None or p.name in subset))
    cameras = {n: read_true_camera(data / name / "gt_dense_cameras" / f"{n}.camera") for n in names}
    query_names = names[1::query_every]
    map_names = [n for n in names if n not in query_names]
    root = work / name
    built, map_root = root / "map_built", root / "map"
    row = {"set": name, "map": len(map_names), "queries": len(query_names), "map_s": float("nan")}
    if not (reuse and (built / "sparse" / "0").is_dir()):
        if root.exists():
            shutil.rmtree(root)
        row["map_s"] = build_map(built, photos, map_names, cameras)
    for folder in ("map", "map_unchanged", "queries_unchanged", "queries_posters", "queries_car", "gt"):
        shutil.rmtree(root / folder, ignore_errors=True)
    map_as(built, map_root, variant)
    model = pycolmap.Reconstruction(str(map_root / "sparse" / "0"))
    row["registered"] = model.num_reg_images()

    unchanged, planted, with_car = root / "queries_unchanged", root / "queries_posters", root / "queries_car"
    for folder in (unchanged, planted, with_car):
        (folder / "images").mkdir(parents=True)
    # At query_scale, pixel-centre coordinates c become (c + 0.5) n - 0.5.
    n_up = query_scale
    K = {n: cameras[n].K for n in query_names}
    write_intrinsics(root / "intrinsics.txt", [(n, {"model": "PINHOLE", "width": SIZE[0] * n_up,
                                                    "height": SIZE[1] * n_up,
                                                    "params": [K[n][0, 0] * n_up, K[n][1, 1] * n_up,
                                                               (K[n][0, 2] + 0.5) * n_up - 0.5,
                                                               (K[n][1, 2] + 0.5) * n_up - 0.5]})
                                               for n in query_names])
    rng = np.random.default_rng(0)
    poster = plant_poster(model, {n: cameras[n] for n in query_names}, rng)
    (root / "gt").mkdir()
    counted = point_states(model, poster)  # the vehicle's points counted unchanged
    states = without_vehicle(model, counted, read_vehicle(name))
    (root / "gt" / "points3D_state.txt").write_text("".join(f"{p} {s}\n" for p, s in states.items()))
    (root / "gt" / "points3D_state_vehicle_unchanged.txt").write_text(
        "".join(f"{p} {s}\n" for p, s in counted.items()))
    row["changed_points"] = sum(s == "changed" for s in states.values())
    row["vehicle_points"] = sum(s == "nuisance" and counted[p] == "unchanged" for p, s in states.items())
    transient = plant_transient(poster, {n: cameras[n] for n in query_names}, rng)
    hidden = hidden_points(model, *transient[:1], cameras[transient[1]]) if transient else set()
    hidden = {p for p in hidden if states[p] == "unchanged"}
    row["car_points"] = len(hidden)
    for n in query_names:
        image = cv2.imread(str(photos / n))
        with_poster, _ = poster.render(image, cameras[n])
        parked = transient[0].render(image, cameras[n])[0] if transient and n == transient[1] else image
        for folder, photo in ((unchanged, image), (planted, with_poster), (with_car, parked)):
            if n_up != 1:
                photo = cv2.resize(photo, (SIZE[0] * n_up, SIZE[1] * n_up), interpolation=cv2.INTER_CUBIC)
            cv2.imwrite(str(folder / "images" / n), photo, [cv2.IMWRITE_JPEG_QUALITY, 92])

    # The VPS: colmap-cd localize on the unchanged photos (a poster is not on the map either way).
    started = time.perf_counter()
    colmap_cd("localize", "--model", map_root / "sparse" / "0", "--database", map_root / "database.db",
              "--images", unchanged / "images", "--intrinsics", root / "intrinsics.txt", "--out", root / "vps.txt",
              "--quiet")
    row["localize_s_per_query"] = (time.perf_counter() - started) / len(query_names)
    vps = {e.name: e for e in read_poses(root / "vps.txt")} if (root / "vps.txt").stat().st_size else {}
    errors = [pose_errors(quaternions_to_rotations(e.qvec)[0], e.tvec, cameras[n].R, cameras[n].t)[0]
              for n, e in vps.items()]
    row["localized"] = len(vps)
    row["vps_error_m"] = float(np.median(errors)) if errors else float("nan")
    write_poses(root / "vps_localized.txt", [(n, quaternions_to_rotations(e.qvec)[0], e.tvec) for n, e in vps.items()])

    clean_root = root / "map_unchanged"
    map_as(built, clean_root, variant)
    run_started = time.time()
    row["run_s"] = run_batch(map_root, planted / "images", root / "vps_localized.txt", root / "intrinsics.txt",
                             "posters", config)
    ws = Workspace.at(map_root)
    with Store(ws.database, readonly=True) as s:
        status = [p.status for p in s.pairs()]
    row["pairs"], row["aligned"] = len(status), status.count("detected")
    row["stage_s"] = stage_seconds(ws, run_started)
    # queries_add records its run once the SIFT of the batch is done: the rest of the run is that.
    row["stage_s"]["ingest"] = row["run_s"] - sum(row["stage_s"].values())
    row["run_peak_mb"] = PEAK_MB.get("run", float("nan"))
    scores = evaluate_points(ws, root / "gt" / "points3D_state.txt")["all"]
    row.update(precision=scores["precision"], recall=scores["recall"], f1=scores["F1"])
    row["precision_vehicle_unchanged"] = evaluate_points(
        ws, root / "gt" / "points3D_state_vehicle_unchanged.txt")["all"]["precision"]
    # Nothing of the map changed; one query has a parked car in front of the wall.
    run_batch(clean_root, with_car / "images", root / "vps_localized.txt", root / "intrinsics.txt", "unchanged",
              config)
    with Store(Workspace.at(clean_root).database, readonly=True) as s:
        marked = {r.point3D_id for r in point_changes(s, changed_only=True)}
    scored = [p for p, state in states.items() if state != "nuisance"]
    row["unchanged_marked"] = len(marked & set(scored)) / len(scored)
    scored = [p for p, state in counted.items() if state != "nuisance"]
    row["unchanged_marked_vehicle_unchanged"] = len(marked & set(scored)) / len(scored)
    row["car_marked"] = len(marked & hidden) / len(hidden) if hidden else float("nan")
    return row


def main() -> int:
    parser = harness.parser(__doc__)
    parser.add_argument("--sets", nargs="+", default=["castle-P30", "fountain-P11"],
                        help="Strecha's sets (default: castle-P30 fountain-P11)")
    parser.add_argument("--data", type=Path, default=DATA, metavar="DIR",
                        help="the strecha_dev data set (default: ../shared/data/strecha_dev)")
    parser.add_argument("--query-every", type=int, default=3, metavar="N",
                        help="every n-th photo is a query (default: 3)")
    parser.add_argument("--config", type=Path, help="a run --config file (default: every default)")
    parser.add_argument("--reuse", action="store_true", help="keep the maps --work holds, redo the rest")
    parser.add_argument("--query-scale", type=int, default=1,
                        help="queries upscaled this many times (3: 3072 x 2049, a phone's size; default: 1)")
    parser.add_argument("--map-variant", choices=MAP_VARIANTS, default="sift",
                        help="the map as COLMAP built it, or as a model folder without a database, whose SIFT "
                             "view init builds (default: sift)")
    args = harness.parse(parser)
    if args.results is None and args.map_variant != "sift":
        args.results = harness.RESULTS / f"real_photos_{args.map_variant}.json"
    if not args.data.is_dir():
        print(f"{args.data}: no such folder (the strecha_dev data set)", file=sys.stderr)
        return 2
    results = harness.Results(__file__, args)
    work = args.work or Path(tempfile.mkdtemp(prefix="real_photos_"))
    table = results.table("sets", [
        ("set", "set", "{}"), ("photos", "photos map / queries (registered)", "{} / {} ({})"),
        ("localised", "localised, VPS error", "{}, {:.1f} cm"), ("pairs", "pairs / aligned", "{} / {}"),
        ("changed", "changed points (GT)", "{}"), ("PRF", "P / R / F1", "{:.3f} / {:.3f} / {:.3f}"),
        ("unchanged_marked", "unchanged photos: points marked", "{:.2f} %"),
        ("vehicle", "the tractor's points (nuisance): counted unchanged, P / marked", "{} : {:.3f} / {:.2f} %"),
        ("map_s", "map s", "{:.0f}"),
        ("localize_s", "localize s/query", "{:.1f}"), ("run_s", "run s", "{:.0f}"),
        ("stage_s", "ingest / align / detect s", "{:.0f} / {:.0f} / {:.0f}"), ("peak_mb", "run peak MB", "{:.0f}"),
        ("car", "car: points behind it marked", "{:.1f} % of {}")])
    for name in args.sets:
        PEAK_MB.clear()
        r = one_set(args.data, name, work, args.query_every, args.config, args.reuse, query_scale=args.query_scale,
                    variant=args.map_variant)
        stages = r["stage_s"]
        table.add(set=r["set"], photos=(r["map"], r["queries"], r["registered"]),
                  localised=(r["localized"], 100 * r["vps_error_m"]), pairs=(r["pairs"], r["aligned"]),
                  changed=r["changed_points"], PRF=(r["precision"], r["recall"], r["f1"]),
                  unchanged_marked=100 * r["unchanged_marked"],
                  vehicle=(r["vehicle_points"], r["precision_vehicle_unchanged"],
                           100 * r["unchanged_marked_vehicle_unchanged"]), map_s=r["map_s"],
                  localize_s=r["localize_s_per_query"], run_s=r["run_s"],
                  stage_s=(stages["ingest"], stages.get("align", 0), stages.get("detect", 0)),
                  peak_mb=r["run_peak_mb"], car=(100 * r["car_marked"], r["car_points"]))
    results.write()
    return 0


if __name__ == "__main__":
    sys.exit(main())
