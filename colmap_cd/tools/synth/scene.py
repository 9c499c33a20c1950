"""The procedural street: geometry, textures at t0 and t1, known changes, illumination, and
the camera traversals (mapping at t0, queries and localisation images at t1).

World frame: x along the street, y across it (left side positive), z up, metres. The street is
built from 48 m blocks; ``small`` has one block, ``medium`` four. Each block carries the same
kinds of change at the same places (with its own random look):

  sign      a shop sign replaced (texture change on a facade)
  mural     a mural painted on a blank wall (texture change)
  removed   a kiosk taken away (structure removed)
  added     a kiosk put up (structure added)
  rebuilt   a facade rebuilt with a new front (texture change of a whole building)
  posters   shop-window posters changed (small texture change)

and nuisances that must not count as change: parked cars moved, foliage changed, a different
sun, exposure and colour cast, VPS pose noise, camera offsets.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from colmap_cd.kernel.segmentation.ade20k import ADE20K_ID
from colmap_cd.tools.synth import textures as tx
from colmap_cd.tools.synth.render import ChangePatch, Quad

BLOCK_M = 48.0
STREET_HALF_WIDTH_M = 8.0  # facades stand at y = +-8
KERB_M = 5.0  # road for |y| < 5, pavement for 5 < |y| < 8
CAMERA_SPACING_M = 2.0
MAP_CAMERA = dict(model="SIMPLE_PINHOLE", width=640, height=480, params=(520.0, 320.0, 240.0))
QUERY_CAMERA = dict(model="SIMPLE_PINHOLE", width=640, height=480, params=(500.0, 320.0, 240.0))
SIZES = {"small": 1, "medium": 4}

#: Classes whose pixels and points never count as change (the ground truth ignores them).
NUISANCE_LABELS = frozenset(ADE20K_ID[n] for n in ("sky", "car", "tree", "road", "sidewalk"))


@dataclass
class Change:
    """One known change between t0 and t1."""

    change_id: int
    kind: str
    description: str
    x_m: float  # position along the street
    side: int  # +1 left, -1 right
    x_from_m: float | None = None  # the stretch of street a whole facade's change spans (rebuilt)
    x_to_m: float | None = None


@dataclass
class Illumination:
    sun: np.ndarray  # (3,) unit vector towards the sun, world
    ambient: float
    diffuse: float
    tint_bgr: np.ndarray  # (3,)
    exposure: float
    gamma: float
    sky_top_bgr: np.ndarray
    sky_horizon_bgr: np.ndarray


ILLUMINATION = {
    0: Illumination(sun=np.array([0.45, 0.55, 0.70]) / np.linalg.norm([0.45, 0.55, 0.70]),
                    ambient=0.65, diffuse=0.45, tint_bgr=np.array([0.95, 1.0, 1.06]),
                    exposure=1.0, gamma=1.0, sky_top_bgr=np.array([210, 150, 90.0]),
                    sky_horizon_bgr=np.array([240, 220, 200.0])),
    1: Illumination(sun=np.array([-0.6, -0.35, 0.45]) / np.linalg.norm([-0.6, -0.35, 0.45]),
                    ambient=0.55, diffuse=0.5, tint_bgr=np.array([1.08, 1.0, 0.9]),
                    exposure=0.8, gamma=1.15, sky_top_bgr=np.array([170, 130, 110.0]),
                    sky_horizon_bgr=np.array([200, 200, 205.0])),
}


def _unit(v) -> np.ndarray:
    return np.asarray(v, np.float64) / np.linalg.norm(v)


#: The hard preset's light: a high sun from the left side at t0 (elevation 52 deg: its shadows
#: fall on the ground and on facades behind trees and kiosks), a low sun from the right side at
#: t1 (elevation 26 deg: the right-hand buildings shade the left facades up to 7 m high), and
#: a weak ambient term, so shadows are 0.35-0.45 of the lit brightness.
HARD_ILLUMINATION = {
    0: Illumination(sun=_unit([0.3, 0.55, 0.8]), ambient=0.45, diffuse=0.7, tint_bgr=np.array([0.95, 1.0, 1.06]),
                    exposure=1.0, gamma=1.0, sky_top_bgr=np.array([210, 150, 90.0]),
                    sky_horizon_bgr=np.array([240, 220, 200.0])),
    1: Illumination(sun=_unit([-0.4, -0.85, 0.46]), ambient=0.38, diffuse=0.8, tint_bgr=np.array([1.1, 1.0, 0.86]),
                    exposure=0.85, gamma=1.15, sky_top_bgr=np.array([170, 130, 110.0]),
                    sky_horizon_bgr=np.array([200, 200, 205.0])),
}
PRESETS = ("default", "hard")


@dataclass
class Scene:
    quads: list[Quad] = field(default_factory=list)
    textures: dict = field(default_factory=dict)  # (texture_key, time) -> BGR uint8
    alphas: dict = field(default_factory=dict)  # texture_key -> float32 alpha
    changes: list[Change] = field(default_factory=list)
    objects: dict = field(default_factory=dict)  # object_id -> description
    num_blocks: int = 1
    illumination: dict = field(default_factory=lambda: ILLUMINATION)  # time -> Illumination
    shadows: bool = False  # cast shadows (the hard preset)
    rebuilt: str = "facade"  # how the rebuilt facade is rebuilt (REBUILT)
    seed: int = 0

    @property
    def length_m(self) -> float:
        return self.num_blocks * BLOCK_M

    def add(self, quad: Quad, texture_t0, texture_t1=None, alpha=None) -> Quad:
        quad.quad_id = len(self.quads)
        self.quads.append(quad)
        self.textures[(quad.texture_key, 0)] = texture_t0
        self.textures[(quad.texture_key, 1)] = texture_t0 if texture_t1 is None else texture_t1
        if alpha is not None:
            self.alphas[quad.texture_key] = alpha
        return quad

    def new_object(self, description: str) -> int:
        oid = len(self.objects) + 1
        self.objects[oid] = description
        return oid

    def members(self, time: int, static_only: bool, active: frozenset | None = None) -> np.ndarray:
        """(num_quads,) bool: quads that exist at ``time`` (static structure only if asked).
        ``active``: the ids of the changes in effect at time 1 (None: every change); the quads
        of a change not in effect exist as at time 0."""
        def exists(q: Quad) -> bool:
            at = 0 if time == 1 and active is not None and q.change_id and q.change_id not in active else time
            return at in q.times and not (static_only and q.nuisance)
        return np.array([exists(q) for q in self.quads])

    def textures_at(self, time: int, active: frozenset | None = None) -> dict:
        """texture_key -> BGR texture at ``time``; at time 1 with ``active``, a quad's change
        patches not in effect show their time-0 texture."""
        out = {key: tex for (key, t), tex in self.textures.items() if t == time}
        if time == 1 and active is not None:
            for q in self.quads:
                if q.patches and any(p.patch_id not in active for p in q.patches):
                    out[q.texture_key] = self._patched(q, active)
        return out

    def _patched(self, quad: Quad, active: frozenset) -> np.ndarray:
        """The quad's time-0 texture with the patches of the ``active`` changes from time 1."""
        tex0, tex1 = self.textures[(quad.texture_key, 0)], self.textures[(quad.texture_key, 1)]
        out = tex0.copy()
        for p in quad.patches:
            if p.patch_id not in active:
                continue
            if tex0.shape != tex1.shape:  # a front replaced whole
                out = tex1.copy()
                continue
            h, w = out.shape[:2]
            rows = slice(round(h * (1 - p.q1)), round(h * (1 - p.q0)))
            cols = slice(round(w * p.s0), round(w * p.s1))
            out[rows, cols] = tex1[rows, cols]
        return out

    def shading(self, time: int, in_shadow: bool = False) -> np.ndarray:
        """(num_quads, 3) colour gain per quad for the sun and tint at ``time``; in_shadow:
        the ambient light only."""
        ill = self.illumination[time]
        normals = np.array([q.normal for q in self.quads])
        lambert = np.abs(normals @ ill.sun)  # quads are two-sided
        gain = ill.ambient + (0.0 if in_shadow else ill.diffuse) * lambert
        return (gain[:, None] * ill.tint_bgr[None, :]).astype(np.float32)


def _box(scene: Scene, centre, size, key_prefix, label, object_id, times, nuisance,
         side_texture, end_texture, top_texture=None, textures_t1=None, change_id=0):
    """Five faces of an axis-aligned box (no bottom). size = (dx, dy, dz)."""
    cx, cy, cz = centre
    dx, dy, dz = size
    x0, x1, y0, y1, z0 = cx - dx / 2, cx + dx / 2, cy - dy / 2, cy + dy / 2, cz
    faces = {
        "ymin": (np.array([x0, y0, z0]), np.array([dx, 0, 0.0]), np.array([0, 0, dz])),
        "ymax": (np.array([x1, y1, z0]), np.array([-dx, 0, 0.0]), np.array([0, 0, dz])),
        "xmin": (np.array([x0, y1, z0]), np.array([0, -dy, 0.0]), np.array([0, 0, dz])),
        "xmax": (np.array([x1, y0, z0]), np.array([0, dy, 0.0]), np.array([0, 0, dz])),
        "top": (np.array([x0, y0, z0 + dz]), np.array([dx, 0, 0.0]), np.array([0, dy, 0])),
    }
    for name, (o, u, v) in faces.items():
        key = f"{key_prefix}_{name}"
        if name in ("ymin", "ymax"):
            tex = side_texture(name)
        elif name == "top":
            tex = top_texture(name) if top_texture else end_texture(name)
        else:
            tex = end_texture(name)
        tex1 = textures_t1(name) if textures_t1 else None
        scene.add(Quad(o, u, v, key, label, object_id, times, nuisance, change_id=change_id), tex, tex1)


def _facade_quad(x0: float, width: float, height: float, side: int):
    """Origin and axes of a facade so that texture s runs left to right seen from the street."""
    y = side * STREET_HALF_WIDTH_M
    if side > 0:
        return np.array([x0, y, 0.0]), np.array([width, 0, 0.0]), np.array([0, 0, height])
    return np.array([x0 + width, y, 0.0]), np.array([-width, 0, 0.0]), np.array([0, 0, height])


def _paste(texture: np.ndarray, patch_tex: np.ndarray, s0: float, q0: float):
    """Paste patch_tex into texture with its bottom-left corner at (s0, q0), shifted (and
    cropped) to stay inside; returns the rectangle (s0, s1, q0, q1) it covers."""
    h, w = texture.shape[:2]
    ph, pw = min(patch_tex.shape[0], h), min(patch_tex.shape[1], w)
    x0 = int(np.clip(round(s0 * w), 0, w - pw))
    y1 = int(np.clip(h - round(q0 * h), ph, h))
    texture[y1 - ph:y1, x0:x0 + pw] = patch_tex[:ph, :pw]
    return x0 / w, (x0 + pw) / w, (h - y1) / h, (h - y1 + ph) / h


#: How the rebuilt facade is rebuilt: facade, a new front from the old one's generator (floors and
#: shop front where they were); modern, a front in another style (pose_probe.py's hardest case).
REBUILT = ("facade", "modern")


def build_scene(seed: int, size: str, preset: str = "default", rebuilt: str = "facade") -> Scene:
    """Build the street deterministically from ``seed``; the hard preset has the same
    geometry and textures, with HARD_ILLUMINATION and cast shadows. ``rebuilt``: REBUILT; the
    rest of the street is the same either way."""
    if size not in SIZES:
        raise ValueError(f"unknown scene size {size!r}; choose from {sorted(SIZES)}")
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    if rebuilt not in REBUILT:
        raise ValueError(f"unknown rebuilt facade {rebuilt!r}; choose from {', '.join(REBUILT)}")
    rng = np.random.default_rng(seed)
    scene = Scene(num_blocks=SIZES[size], rebuilt=rebuilt, seed=seed)
    if preset == "hard":
        scene.illumination, scene.shadows = HARD_ILLUMINATION, True
    length = scene.length_m
    margin = 14.0
    ground = scene.new_object("ground")
    # Ground tiles repeat every 9-14 m, more than the map pairs' baseline: a period equal to the
    # camera spacing would match repeated paving as one point and triangulate it at infinity.
    for key, y0, y1, label, tile in (("road", -KERB_M, KERB_M, "road", 13.7),
                                     ("pavement_left", KERB_M, STREET_HALF_WIDTH_M, "sidewalk", 9.3),
                                     ("pavement_right", -STREET_HALF_WIDTH_M, -KERB_M, "sidewalk", 9.7)):
        tex = tx.road_tile(rng, tile) if label == "road" else tx.sidewalk_tile(rng, tile)
        scene.add(Quad(np.array([-margin, y0, 0.0]), np.array([length + 2 * margin, 0, 0]),
                       np.array([0, y1 - y0, 0.0]), key, ADE20K_ID[label], ground, tile_m=tile), tex)
    for block in range(scene.num_blocks):
        _build_block(scene, rng, block, first=block == 0, last=block == scene.num_blocks - 1)
    return scene


def _buildings(scene, rng, side, x_start, x_end, key_prefix):
    """Facades from x_start to x_end on one side; returns [(quad, x0, width, height)]."""
    out = []
    x = x_start
    while x < x_end - 1e-6:
        width = min(float(rng.uniform(7.0, 11.0)), x_end - x)
        if x_end - (x + width) < 4.0:
            width = x_end - x
        height = float(rng.uniform(9.0, 16.0))
        oid = scene.new_object(f"building side {side:+d} x {x:.1f}-{x + width:.1f}")
        o, u, v = _facade_quad(x, width, height, side)
        key = f"{key_prefix}_{len(out)}"
        tex = tx.facade(width, height, rng)
        quad = scene.add(Quad(o, u, v, key, ADE20K_ID["building"], oid), tex)
        out.append((quad, x, width, height))
        x += width
    return out


def _quad_at(buildings, x):
    for quad, x0, width, height in buildings:
        if x0 <= x < x0 + width:
            return quad, x0, width, height
    raise ValueError(f"no facade at x = {x}")


def _s_of(x, x0, width, side):
    """Texture coordinate s of street position x on a facade (left side runs +x)."""
    return (x - x0) / width if side > 0 else (x0 + width - x) / width


def _change_patch(scene, quad, patch_tex, s0, q0, change_id):
    tex1 = scene.textures[(quad.texture_key, 1)].copy()
    s0, s1, q0, q1 = _paste(tex1, patch_tex, s0, q0)
    scene.textures[(quad.texture_key, 1)] = tex1
    quad.patches.append(ChangePatch(s0, s1, q0, q1, change_id))


def _build_block(scene: Scene, rng, block: int, first: bool, last: bool):
    bx = block * BLOCK_M
    start = bx - (14.0 if first else 0.0)
    end = bx + BLOCK_M + (14.0 if last else 0.0)
    left = _buildings(scene, rng, +1, start, end, f"b{block}_facadeL")
    right = _buildings(scene, rng, -1, start, end, f"b{block}_facadeR")

    def new_change(kind, description, x, side):
        c = Change(len(scene.changes) + 1, kind, description, bx + x, side)
        scene.changes.append(c)
        return c

    # sign replaced: a new board across the shop front of the left facade at x = 8.
    c = new_change("sign", "shop sign replaced", 8.0, +1)
    quad, x0, width, height = _quad_at(left, c.x_m)
    board = tx.sign(3.5, 1.0, rng)
    _change_patch(scene, quad, board, _s_of(c.x_m - 1.75, x0, width, +1), 2.55 / height, c.change_id)

    # mural painted on the right facade around x = 16, first floor upwards.
    c = new_change("mural", "mural painted on a wall", 16.0, -1)
    quad, x0, width, height = _quad_at(right, c.x_m)
    w = min(5.0, width - 0.5)
    art = tx.mural(w, min(5.0, height - 4.0), rng)
    s_left = max(0.0, _s_of(c.x_m + w / 2, x0, width, -1))
    _change_patch(scene, quad, art, s_left, 3.8 / height, c.change_id)

    # kiosk removed from the left pavement at x = 24.
    c = new_change("removed", "kiosk removed", 24.0, +1)
    _kiosk(scene, rng, (c.x_m, 6.6), times=(0,), key=f"b{block}_kiosk_removed", change_id=c.change_id)

    # kiosk added on the right pavement at x = 32.
    c = new_change("added", "kiosk added", 32.0, -1)
    _kiosk(scene, rng, (c.x_m, -6.6), times=(1,), key=f"b{block}_kiosk_added", change_id=c.change_id)

    # facade rebuilt: the left building at x = 40 gets a wholly new front.
    c = new_change("rebuilt", "facade rebuilt", 40.0, +1)
    quad, x0, width, height = _quad_at(left, c.x_m)
    c.x_from_m, c.x_to_m = x0, x0 + width
    scene.textures[(quad.texture_key, 1)] = tx.facade(width, height, rng)
    if scene.rebuilt == "modern":  # its own random stream: the rest of the street stays as it is
        c.description = "facade rebuilt in another style"
        front = tx.modern_front(width, height, np.random.default_rng([scene.seed, block, 3]))
        scene.textures[(quad.texture_key, 1)] = front
    quad.patches.append(ChangePatch(0.0, 1.0, 0.0, 1.0, c.change_id))

    # posters changed in a right-side shop window at x = 44.
    c = new_change("posters", "shop-window posters changed", 44.0, -1)
    quad, x0, width, height = _quad_at(right, c.x_m)
    posters = np.concatenate([tx.poster(0.9, 1.3, rng), tx.poster(0.9, 1.3, rng)], axis=1)
    _change_patch(scene, quad, posters, _s_of(c.x_m + 0.9, x0, width, -1), 0.6 / height, c.change_id)

    # An unchanged kiosk, so that kiosks as such are not evidence of change.
    _kiosk(scene, rng, (bx + 4.0, -6.6), times=(0, 1), key=f"b{block}_kiosk_static")

    # Parked cars: different cars at different places at t0 and t1 (nuisance).
    for time in (0, 1):
        for side in (+1, -1):
            x = bx + float(rng.uniform(0, 5))
            while x < bx + BLOCK_M - 4:
                if rng.random() < 0.55:
                    _car(scene, rng, (x + 2.1, side * 4.0), time, f"b{block}_car_t{time}_{side:+d}_{x:.0f}")
                x += float(rng.uniform(5.0, 9.0))
    # Trees on the pavement; the crowns look different at t1 (nuisance).
    for side in (+1, -1):
        for x in np.arange(bx + 6.0, bx + BLOCK_M, 12.0) + rng.uniform(-1, 1):
            _tree(scene, rng, (float(x), side * 5.6), f"b{block}_tree_{side:+d}_{x:.0f}")


def _kiosk(scene, rng, xy, times, key, change_id=0):
    oid = scene.new_object(f"kiosk at x {xy[0]:.1f} y {xy[1]:.1f}, times {times}")
    size = (2.2, 1.4, 2.6)
    _box(scene, (xy[0], xy[1], 0.0), size, key, ADE20K_ID["booth"], oid, times, False,
         side_texture=lambda _n: tx.kiosk(size[0], size[2], rng),
         end_texture=lambda _n: tx.kiosk(size[1], size[2], rng),
         top_texture=lambda _n: tx.trunk(size[0], size[1], rng), change_id=change_id)


def _car(scene, rng, xy, time, key):
    oid = scene.new_object(f"car at x {xy[0]:.1f} y {xy[1]:.1f}, time {time}")
    colour = tuple(int(c) for c in rng.integers(20, 235, 3))
    size = (4.2, 1.8, 1.45)
    _box(scene, (xy[0], xy[1], 0.0), size, key, ADE20K_ID["car"], oid, (time,), True,
         side_texture=lambda _n: tx.car(size[0], size[2], rng, colour),
         end_texture=lambda _n: tx.car(size[1], size[2], rng, colour),
         top_texture=lambda _n: tx.car(size[0], size[1], rng, colour))


def _tree(scene, rng, xy, key):
    oid = scene.new_object(f"tree at x {xy[0]:.1f} y {xy[1]:.1f}")
    x, y = xy
    trunk = tx.trunk(0.35, 2.6, rng)
    crown_w, crown_h = float(rng.uniform(2.5, 3.5)), float(rng.uniform(2.8, 3.6))
    for k, (u, o) in enumerate(((np.array([0.35, 0, 0]), np.array([x - 0.175, y, 0.0])),
                                (np.array([0, 0.35, 0]), np.array([x, y - 0.175, 0.0])))):
        scene.add(Quad(o, u, np.array([0, 0, 2.6]), f"{key}_trunk{k}", ADE20K_ID["tree"], oid,
                       (0, 1), nuisance=True), trunk)
    for k, axis in enumerate((np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))):
        tex0, alpha0 = tx.foliage(crown_w, crown_h, rng)
        tex1, _ = tx.foliage(crown_w, crown_h, rng)
        # The crown's outline stays; its leaves (texture) change between t0 and t1.
        o = np.array([x, y, 2.3]) - axis * crown_w / 2
        scene.add(Quad(o, axis * crown_w, np.array([0, 0, crown_h]), f"{key}_crown{k}",
                       ADE20K_ID["tree"], oid, (0, 1), nuisance=True, alpha=True),
                  tex0, tex1, alpha0)
