"""Ray-casting renderer for scenes made of textured planar quads.

Every pixel ray is intersected with every quad that survives frustum culling; the nearest
hit wins (a z-buffer over quads). One pass produces several *layers* at once, each a subset
of the quads (for example "everything at t1" and "static structure at t0"), so the images
and their ground truth come from the same ray intersections.

Frames and conventions:
  - world: x along the street, y across it (left positive), z up; metres.
  - camera: COLMAP's (x right, y down, z forward); ``cam_from_world`` maps world points to
    camera points, ``p_cam = R @ p_world + t``.
  - pixels: COLMAP's convention, the centre of the top-left pixel is (0.5, 0.5).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from colmap_cd.kernel.lens import Lens

NEAR_M = 0.05


@dataclass
class Quad:
    """A planar rectangle ``origin + s * u_axis + q * v_axis`` for s, q in [0, 1].

    ``texture_key`` names the texture (looked up per time in the scene); ``tile_m`` repeats the
    texture every tile_m metres along each axis (0 stretches it once over the quad).
    ``v_axis`` points "up" in texture space: q = 1 is the texture's top row.
    """

    origin: np.ndarray  # (3,) world
    u_axis: np.ndarray  # (3,) world, full width
    v_axis: np.ndarray  # (3,) world, full height
    texture_key: str
    label: int  # ADE20K-150 class id (0-based)
    object_id: int
    times: tuple[int, ...] = (0, 1)
    nuisance: bool = False
    alpha: bool = False
    tile_m: float = 0.0
    quad_id: int = -1
    patches: list = field(default_factory=list)  # ChangePatch on this quad
    change_id: int = 0  # the change whose state decides whether the quad exists (a kiosk removed or added)

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.u_axis, self.v_axis)
        return n / np.linalg.norm(n)

    def corners(self) -> np.ndarray:
        o, u, v = self.origin, self.u_axis, self.v_axis
        return np.stack([o, o + u, o + u + v, o + v])


@dataclass
class ChangePatch:
    """A rectangle [s0, s1] x [q0, q1] of a quad whose texture differs between t0 and t1."""

    s0: float
    s1: float
    q0: float
    q1: float
    patch_id: int


def pixel_rays(K: np.ndarray, width: int, height: int, lens: Lens | None = None) -> np.ndarray:
    """Camera-frame ray directions (z = 1), (H, W, 3) float32, for COLMAP pixel centres; with
    a lens (a camera with distortion, K its calibration matrix), through its distortion."""
    if lens is not None and lens.distorted:
        pix = lens.pinhole_grid()
    else:
        u = np.arange(width, dtype=np.float64) + 0.5
        v = np.arange(height, dtype=np.float64) + 0.5
        pix = np.stack(np.meshgrid(u, v), axis=-1)
    pix = np.concatenate([pix, np.ones(pix.shape[:2] + (1,))], axis=-1)
    return (pix @ np.linalg.inv(K).T).astype(np.float32)


def _clip_polygon_near(points_cam: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a convex polygon (N, 3) against z >= NEAR_M."""
    out = []
    n = len(points_cam)
    for i in range(n):
        a, b = points_cam[i], points_cam[(i + 1) % n]
        a_in, b_in = a[2] >= NEAR_M, b[2] >= NEAR_M
        if a_in:
            out.append(a)
        if a_in != b_in:
            w = (NEAR_M - a[2]) / (b[2] - a[2])
            out.append(a + w * (b - a))
    return np.array(out)


def quad_pixel_box(quad: Quad, K, R, t, width, height, lens: Lens | None = None):
    """Pixel bounding box (x0, y0, x1, y1), exclusive ends, of a quad's image, or None. With a
    lens, the box of the distorted image of the quad's pinhole box (within the lens's domain)."""
    cam = quad.corners() @ R.T + t
    clipped = _clip_polygon_near(cam)
    if len(clipped) < 3:
        return None
    proj = clipped @ K.T
    xy = proj[:, :2] / proj[:, 2:3]
    if lens is not None and lens.distorted:
        lo, hi = np.maximum(xy.min(0), lens.domain[0]), np.minimum(xy.max(0), lens.domain[1])
        if np.any(lo >= hi):
            return None
        # The image of a box's border bounds the image of the box.
        s = np.linspace(0, 1, 33)[:, None]
        border = np.concatenate([lo + s * [hi[0] - lo[0], 0], lo + s * [0, hi[1] - lo[1]],
                                 hi - s * [hi[0] - lo[0], 0], hi - s * [0, hi[1] - lo[1]]])
        xy = lens.to_image(border)
        xy = xy[np.all(np.isfinite(xy), axis=1)]
        if len(xy) == 0:
            return None
    x0 = int(np.clip(np.floor(xy[:, 0].min()) - 1, 0, width))
    x1 = int(np.clip(np.ceil(xy[:, 0].max()) + 1, 0, width))
    y0 = int(np.clip(np.floor(xy[:, 1].min()) - 1, 0, height))
    y1 = int(np.clip(np.ceil(xy[:, 1].max()) + 1, 0, height))
    if x0 >= x1 or y0 >= y1:
        return None
    return x0, y0, x1, y1


@dataclass
class Layer:
    """Nearest-hit buffers for one quad subset. All arrays are (H, W)."""

    depth: np.ndarray  # ray parameter = camera-frame z for unit-z rays; inf where nothing
    quad_index: np.ndarray  # int32 index into the quad list, -1 where nothing (sky)
    s: np.ndarray
    q: np.ndarray


def ray_cast(quads: list[Quad], layer_members: list[np.ndarray], alpha_textures: dict,
             K: np.ndarray, cam_from_world_R: np.ndarray, cam_from_world_t: np.ndarray,
             width: int, height: int, rays_cam: np.ndarray | None = None,
             lens: Lens | None = None) -> list[Layer]:
    """Intersect every pixel ray with the quads and keep the nearest hit per layer.

    Args:
      quads: the scene's quads.
      layer_members: one bool array (len(quads),) per layer: which quads the layer contains.
      alpha_textures: texture_key -> (h, w) float32 alpha in [0, 1] for quads with alpha.
      K: (3, 3) intrinsics; cam_from_world_R (3, 3), cam_from_world_t (3,).
      rays_cam: pixel_rays(K, width, height, lens), when the caller has them already.
      lens: the camera's distortion (colmap_cd.kernel.lens.Lens), or None for a pinhole.
    Returns one Layer per entry of layer_members.
    """
    R = np.asarray(cam_from_world_R, dtype=np.float64)
    t = np.asarray(cam_from_world_t, dtype=np.float64)
    if rays_cam is None:
        rays_cam = pixel_rays(K, width, height, lens)
    # Camera rays scaled so that the ray parameter equals camera-frame depth.
    rays_world = rays_cam @ R.astype(np.float32)  # (H, W, 3): R^T applied per ray
    centre = (-R.T @ t).astype(np.float32)
    layers = [Layer(np.full((height, width), np.inf, np.float32),
                    np.full((height, width), -1, np.int32),
                    np.zeros((height, width), np.float32),
                    np.zeros((height, width), np.float32)) for _ in layer_members]
    members = np.stack(layer_members, axis=1) if layer_members else np.zeros((len(quads), 0), bool)
    for qi, quad in enumerate(quads):
        if not members[qi].any():
            continue
        box = quad_pixel_box(quad, K, R, t, width, height, lens)
        if box is None:
            continue
        x0, y0, x1, y1 = box
        rays = rays_world[y0:y1, x0:x1]
        n = quad.normal.astype(np.float32)
        u = quad.u_axis.astype(np.float32)
        v = quad.v_axis.astype(np.float32)
        co = centre - quad.origin.astype(np.float32)
        denom = rays @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = -(co @ n) / denom
        s = ((co @ u) + depth * (rays @ u)) / float(u @ u)
        q = ((co @ v) + depth * (rays @ v)) / float(v @ v)
        hit = (depth > NEAR_M) & (s >= 0) & (s <= 1) & (q >= 0) & (q <= 1)
        if quad.alpha and hit.any():
            alpha = alpha_textures[quad.texture_key]
            ah, aw = alpha.shape
            a = cv2.remap(alpha, (s * aw).astype(np.float32), ((1 - q) * ah).astype(np.float32),
                          cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
            hit &= a > 0.5
        if not hit.any():
            continue
        for li, layer in enumerate(layers):
            if not members[qi, li]:
                continue
            region = layer.depth[y0:y1, x0:x1]
            nearer = hit & (depth < region)
            region[nearer] = depth[nearer]
            layer.quad_index[y0:y1, x0:x1][nearer] = qi
            layer.s[y0:y1, x0:x1][nearer] = s[nearer]
            layer.q[y0:y1, x0:x1][nearer] = q[nearer]
    return layers


SHADOW_BIAS_M = 0.02  # a surface does not shadow itself: shadow rays start this far along


def sun_visibility(points: np.ndarray, own_quad: np.ndarray, quads: list[Quad], members: np.ndarray,
                   alpha_textures: dict, sun: np.ndarray) -> np.ndarray:
    """(N,) float32: 1 where the sun reaches world points (N, 3), 0 where a quad of ``members``
    (bool, len(quads)) lies between them and the sun (unit vector towards it); alpha-textured
    quads (foliage) shadow where their alpha is set. own_quad (N,) is the quad each point lies
    on (-1 for none: no point), which never shadows its own points.

    Each quad is tested only against the points whose shadow rays can cross it: those inside
    its bounding box in a plane orthogonal to the sun (points sorted along one axis of it).
    """
    lit = np.ones(len(points), np.float32)
    e1 = np.cross(sun, [0.0, 0.0, 1.0] if abs(sun[2]) < 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    basis = np.stack([e1, np.cross(sun, e1)], axis=1)
    order = np.nonzero(own_quad >= 0)[0]
    flat = points[order] @ basis  # (M, 2) coordinates across the sun's rays
    sort = np.argsort(flat[:, 0], kind="stable")
    order, flat = order[sort], flat[sort]
    along = points[order] @ sun
    for qi, quad in enumerate(quads):
        if not members[qi]:
            continue
        corners = quad.corners()
        c2 = corners @ basis
        lo, hi = c2.min(0), c2.max(0)
        a, b = np.searchsorted(flat[:, 0], lo[0], "left"), np.searchsorted(flat[:, 0], hi[0], "right")
        sel = (flat[a:b, 1] >= lo[1]) & (flat[a:b, 1] <= hi[1]) & (along[a:b] < (corners @ sun).max())
        idx = order[a:b][sel]
        idx = idx[(own_quad[idx] != qi) & (lit[idx] > 0)]
        if len(idx) == 0:
            continue
        n = quad.normal
        denom = float(sun @ n)
        if abs(denom) < 1e-9:
            continue
        p = points[idx]
        t = ((quad.origin - p) @ n) / denom
        hit_point = p + t[:, None] * sun - quad.origin
        s_coord = (hit_point @ quad.u_axis) / float(quad.u_axis @ quad.u_axis)
        q_coord = (hit_point @ quad.v_axis) / float(quad.v_axis @ quad.v_axis)
        blocked = (t > SHADOW_BIAS_M) & (s_coord >= 0) & (s_coord <= 1) & (q_coord >= 0) & (q_coord <= 1)
        if quad.alpha and blocked.any():
            alpha = alpha_textures[quad.texture_key]
            ah, aw = alpha.shape
            cols = np.clip((s_coord * aw).astype(int), 0, aw - 1)
            rows = np.clip(((1 - q_coord) * ah).astype(int), 0, ah - 1)
            blocked &= alpha[rows, cols] > 0.5
        lit[idx[blocked]] = 0.0
    return lit


def shade(layer: Layer, quads: list[Quad], textures: dict, shading: np.ndarray,
          sky: np.ndarray, lit: np.ndarray | None = None, shadow_shading: np.ndarray | None = None) -> np.ndarray:
    """Colour a layer: texture lookup per hit pixel times the quad's shading, sky elsewhere.

    Args:
      textures: texture_key -> (h, w, 3) uint8 BGR texture for the layer's time.
      shading: (len(quads), 3) float32 per-quad colour gain (illumination at that time).
      sky: (H, W, 3) float32 BGR sky image.
      lit: (H, W) float32 in [0, 1], the sun's visibility per pixel (sun_visibility), with
        shadow_shading (len(quads), 3) the gain where the sun does not reach; None: all lit.
    Returns (H, W, 3) float32 BGR in [0, 255] (before exposure and noise).
    """
    out = sky.copy()
    for qi in np.unique(layer.quad_index):
        if qi < 0:
            continue
        quad = quads[qi]
        ys, xs = np.nonzero(layer.quad_index == qi)
        y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
        sel = layer.quad_index[y0:y1, x0:x1] == qi
        tex = textures[quad.texture_key]
        th, tw = tex.shape[:2]
        s = layer.s[y0:y1, x0:x1]
        q = layer.q[y0:y1, x0:x1]
        if quad.tile_m > 0:
            mx = s * (np.linalg.norm(quad.u_axis) / quad.tile_m) * tw
            my = (1 - q) * (np.linalg.norm(quad.v_axis) / quad.tile_m) * th
            border = cv2.BORDER_WRAP
        else:
            mx, my = s * tw, (1 - q) * th
            border = cv2.BORDER_REPLICATE
        # Texel centres sit at half-integers; remap samples integer positions.
        colour = cv2.remap(tex, (mx - 0.5).astype(np.float32), (my - 0.5).astype(np.float32),
                           cv2.INTER_LINEAR, borderMode=border).astype(np.float32)
        region = out[y0:y1, x0:x1]
        if lit is None:
            region[sel] = colour[sel] * shading[qi]
        else:
            light = lit[y0:y1, x0:x1][sel][:, None]
            region[sel] = colour[sel] * (shadow_shading[qi] + light * (shading[qi] - shadow_shading[qi]))
    return out
