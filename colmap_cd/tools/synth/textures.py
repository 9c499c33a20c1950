"""Procedural textures (BGR uint8) for the synthetic street: facades, signs, murals, kiosks,
cars, foliage, road and pavement. Every function takes its own ``numpy.random.Generator`` so
the scene is deterministic for a seed.

The textures are built to give SIFT something to hold on to across an illumination change:
printed text, window grids, paving joints and multi-scale noise.
"""

from __future__ import annotations

import cv2
import numpy as np

PX_PER_M = 40  # texture resolution on facades and objects

_FONTS = [cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_COMPLEX,
          cv2.FONT_HERSHEY_TRIPLEX, cv2.FONT_HERSHEY_PLAIN]
_LETTERS = "ABCDEFGHJKLMNPRSTUVWXYZ0123456789&"


def _size(width_m: float, height_m: float) -> tuple[int, int]:
    return max(8, int(round(width_m * PX_PER_M))), max(8, int(round(height_m * PX_PER_M)))


def noise(h: int, w: int, rng: np.random.Generator, scales=(4, 16, 64),
          weights=(0.5, 0.3, 0.2)) -> np.ndarray:
    """Multi-scale value noise in [0, 1], (h, w) float32."""
    out = np.zeros((h, w), np.float32)
    for cell, wt in zip(scales, weights):
        gh, gw = max(2, h // cell + 2), max(2, w // cell + 2)
        g = rng.random((gh, gw)).astype(np.float32)
        out += wt * cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
    return np.clip(out, 0, 1)


def _colour(rng, lo=40, hi=230) -> tuple[int, int, int]:
    return tuple(int(c) for c in rng.integers(lo, hi, 3))


def _tinted(h, w, colour, rng, amount=40.0) -> np.ndarray:
    n = noise(h, w, rng)[..., None]
    base = np.array(colour, np.float32)[None, None, :]
    return np.clip(base + (n - 0.5) * 2 * amount, 0, 255).astype(np.uint8)


def _text(img, rng, box, colour, max_lines=2):
    """Random upper-case words fitted into box = (x0, y0, x1, y1)."""
    x0, y0, x1, y1 = box
    bw, bh = x1 - x0, y1 - y0
    lines = int(rng.integers(1, max_lines + 1))
    font = _FONTS[int(rng.integers(len(_FONTS)))]
    for li in range(lines):
        word = "".join(rng.choice(list(_LETTERS), int(rng.integers(3, 9))))
        (tw, th), _ = cv2.getTextSize(word, font, 1.0, 2)
        scale = min(0.9 * bw / max(tw, 1), 0.8 * bh / lines / max(th, 1))
        if scale <= 0.05:
            continue
        thick = max(1, int(round(scale * 2)))
        (tw, th), _ = cv2.getTextSize(word, font, scale, thick)
        x = x0 + (bw - tw) // 2
        y = y0 + int((li + 0.5) * bh / lines + th / 2)
        cv2.putText(img, word, (int(x), int(y)), font, scale, colour, thick, cv2.LINE_AA)


def sign(width_m: float, height_m: float, rng: np.random.Generator) -> np.ndarray:
    """A shop sign: a coloured board with a border and lettering."""
    w, h = _size(width_m, height_m)
    bg = _colour(rng)
    img = _tinted(h, w, bg, rng, 15)
    fg = tuple(255 - c for c in bg)
    cv2.rectangle(img, (2, 2), (w - 3, h - 3), fg, max(1, h // 20))
    _text(img, rng, (h // 8, h // 8, w - h // 8, h - h // 8), fg)
    return img


def poster(width_m: float, height_m: float, rng: np.random.Generator) -> np.ndarray:
    """A poster: shapes, a headline and small print."""
    w, h = _size(width_m, height_m)
    img = _tinted(h, w, _colour(rng, 120, 250), rng, 20)
    for _ in range(int(rng.integers(3, 7))):
        c = _colour(rng, 0, 255)
        kind = rng.integers(3)
        p = (int(rng.integers(w)), int(rng.integers(h // 3, h)))
        r = int(rng.integers(max(2, w // 10), max(3, w // 3)))
        if kind == 0:
            cv2.circle(img, p, r, c, -1, cv2.LINE_AA)
        elif kind == 1:
            cv2.rectangle(img, p, (p[0] + r, p[1] + r // 2), c, -1)
        else:
            pts = rng.integers(0, [w, h], (3, 2)).astype(np.int32)
            cv2.fillPoly(img, [pts], c, cv2.LINE_AA)
    _text(img, rng, (0, 0, w, h // 3), _colour(rng, 0, 80))
    _text(img, rng, (w // 10, int(h * 0.8), w - w // 10, h), (20, 20, 20), 3)
    return img


def mural(width_m: float, height_m: float, rng: np.random.Generator) -> np.ndarray:
    """A painted mural: large colourful shapes, stripes and a slogan."""
    w, h = _size(width_m, height_m)
    img = _tinted(h, w, _colour(rng), rng, 30)
    for _ in range(int(rng.integers(10, 20))):
        c = _colour(rng, 0, 255)
        p = (int(rng.integers(w)), int(rng.integers(h)))
        r = int(rng.integers(max(3, min(w, h) // 12), max(4, min(w, h) // 3)))
        if rng.random() < 0.5:
            cv2.circle(img, p, r, c, -1, cv2.LINE_AA)
        else:
            pts = (np.array(p) + rng.integers(-r, r, (int(rng.integers(3, 6)), 2))).astype(np.int32)
            cv2.fillPoly(img, [pts], c, cv2.LINE_AA)
    for _ in range(int(rng.integers(2, 5))):
        y = int(rng.integers(h))
        cv2.line(img, (0, y), (w, int(rng.integers(h))), _colour(rng, 0, 255),
                 int(rng.integers(3, 12)), cv2.LINE_AA)
    _text(img, rng, (w // 8, h // 3, w - w // 8, 2 * h // 3), _colour(rng, 0, 255))
    return img


def facade(width_m: float, height_m: float, rng: np.random.Generator) -> np.ndarray:
    """A building front: plaster or brick, a grid of windows, a shop front with a sign."""
    w, h = _size(width_m, height_m)
    wall = _colour(rng, 70, 210)
    img = _tinted(h, w, wall, rng, 35)
    if rng.random() < 0.5:  # brick courses
        for y in range(0, h, 6):
            cv2.line(img, (0, y), (w, y), tuple(int(0.8 * c) for c in wall), 1)
            off = 6 if (y // 6) % 2 else 0
            for x in range(off, w, 12):
                cv2.line(img, (x, y), (x, y + 6), tuple(int(0.8 * c) for c in wall), 1)
    floor_px = 3 * PX_PER_M
    shop_px = int(3.5 * PX_PER_M)
    bay_px = int(rng.uniform(2.0, 3.0) * PX_PER_M)
    win_w = int(bay_px * rng.uniform(0.45, 0.65))
    win_h = int(floor_px * rng.uniform(0.45, 0.6))
    frame = _colour(rng, 200, 255) if rng.random() < 0.5 else _colour(rng, 20, 70)
    nbays = max(1, w // bay_px)
    margin = (w - nbays * bay_px) // 2
    for top in range(h - shop_px - floor_px, 0, -floor_px):
        for b in range(nbays):
            x = margin + b * bay_px + (bay_px - win_w) // 2
            y = top + (floor_px - win_h) // 2
            glass = noise(win_h, win_w, rng, (3, 12), (0.5, 0.5))
            tone = rng.uniform(30, 120)
            img[y:y + win_h, x:x + win_w] = np.clip(tone + glass[..., None] * 60, 0, 255)
            cv2.rectangle(img, (x, y), (x + win_w, y + win_h), frame, 3)
            cv2.line(img, (x + win_w // 2, y), (x + win_w // 2, y + win_h), frame, 2)
            if rng.random() < 0.3:  # a balcony rail or a flower box
                cv2.rectangle(img, (x - 4, y + win_h), (x + win_w + 4, y + win_h + 8), frame, -1)
    # Ground floor: shop windows and a door, the sign above them.
    y0 = h - shop_px
    cv2.rectangle(img, (0, y0), (w, h), tuple(int(0.6 * c) for c in wall), -1)
    x = 6
    while x < w - 20:
        sw = int(rng.uniform(1.2, 2.5) * PX_PER_M)
        if rng.random() < 0.25:  # a door
            dw = int(1.1 * PX_PER_M)
            cv2.rectangle(img, (x, h - int(2.3 * PX_PER_M)), (x + dw, h), _colour(rng, 20, 120), -1)
            cv2.circle(img, (x + dw - 8, h - PX_PER_M), 3, (200, 200, 200), -1)
            x += dw + 8
            continue
        sw = min(sw, w - 6 - x)
        gy = h - int(2.6 * PX_PER_M)
        glass = noise(h - gy - 12, sw, rng, (3, 10), (0.6, 0.4))
        img[gy:h - 12, x:x + sw] = np.clip(60 + glass[..., None] * 110, 0, 255)
        if rng.random() < 0.6:
            p = poster(sw * 0.4 / PX_PER_M, sw * 0.55 / PX_PER_M, rng)
            py, px = gy + 10, x + sw // 4
            ph, pw = p.shape[:2]
            if py + ph < h - 12 and px + pw < x + sw:
                img[py:py + ph, px:px + pw] = p
        x += sw + 8
    board = sign(width_m * rng.uniform(0.5, 0.85), 0.7, rng)
    bh, bw = board.shape[:2]
    bx = int(rng.integers(0, max(1, w - bw)))
    img[y0 + 4:y0 + 4 + bh, bx:bx + bw] = board[:min(bh, h - y0 - 4)]
    return img


def modern_front(width_m: float, height_m: float, rng: np.random.Generator) -> np.ndarray:
    """A rebuilt front in another style: a glass curtain wall (mullions 1.2-1.7 m apart,
    spandrel bands at 3.6-4.2 m floors, reflections) over a glazed ground floor, so that nothing
    of an old facade's layout (window grid, shop front) is where it was."""
    w, h = _size(width_m, height_m)
    glass = noise(h, w, rng, (6, 24, 96), (0.4, 0.4, 0.2))
    tint = np.array(_colour(rng, 60, 160), np.float32)
    img = np.clip(tint[None, None] * (0.55 + 0.5 * glass[..., None]), 0, 255).astype(np.uint8)
    metal = _colour(rng, 150, 235) if rng.random() < 0.5 else _colour(rng, 25, 60)
    panel = _colour(rng, 90, 230)
    floor_px = int(rng.uniform(3.6, 4.2) * PX_PER_M)
    band_px = int(rng.uniform(0.5, 0.9) * PX_PER_M)
    for top in range(h - int(4.8 * PX_PER_M), 0, -floor_px):
        img[max(0, top - band_px):top] = _tinted(min(band_px, top), w, panel, rng, 18)
    mullion_px = int(rng.uniform(1.2, 1.7) * PX_PER_M)
    for x in range(int(rng.uniform(0.2, 0.9) * mullion_px), w, mullion_px):
        cv2.line(img, (x, 0), (x, h), metal, 4)
    y0 = h - int(4.8 * PX_PER_M)
    cv2.line(img, (0, y0), (w, y0), metal, 8)
    if rng.random() < 0.7:  # the new tenant's name across the top of the ground floor
        _text(img, rng, (int(0.1 * w), y0 + 10, int(0.9 * w), y0 + 10 + int(0.6 * PX_PER_M)), (245, 245, 245))
    return img


def kiosk(width_m: float, height_m: float, rng: np.random.Generator) -> np.ndarray:
    """One side of a street kiosk: a panelled box covered in posters and a name board."""
    w, h = _size(width_m, height_m)
    img = _tinted(h, w, _colour(rng, 60, 200), rng, 25)
    pw = max(8, w // 2 - 6)
    for i in range(2):
        p = poster(pw / PX_PER_M, (h * 0.55) / PX_PER_M, rng)
        ph, pwid = p.shape[:2]
        x, y = 4 + i * (pw + 4), h // 4
        img[y:y + ph, x:x + pwid] = p[:h - y, :w - x]
    board = sign(width_m * 0.9, height_m * 0.18, rng)
    img[2:2 + board.shape[0], (w - board.shape[1]) // 2:(w - board.shape[1]) // 2 + board.shape[1]] = board
    return img


def car(width_m: float, height_m: float, rng: np.random.Generator, colour=None) -> np.ndarray:
    """A car side or end: painted body, dark windows, wheels, a number plate."""
    w, h = _size(width_m, height_m)
    body = colour if colour is not None else _colour(rng)
    img = _tinted(h, w, body, rng, 12)
    cv2.rectangle(img, (w // 8, h // 10), (w - w // 8, h // 2), (40, 40, 45), -1)
    cv2.line(img, (w // 2, h // 10), (w // 2, h // 2), body, 4)
    if w > h * 1.5:
        for cx in (w // 5, 4 * w // 5):
            cv2.circle(img, (cx, h - h // 8), h // 5, (20, 20, 20), -1)
            cv2.circle(img, (cx, h - h // 8), h // 10, (150, 150, 150), -1)
    else:
        cv2.rectangle(img, (w // 3, 2 * h // 3), (2 * w // 3, 2 * h // 3 + h // 8), (230, 230, 230), -1)
        _text(img, rng, (w // 3, 2 * h // 3, 2 * w // 3, 2 * h // 3 + h // 8), (10, 10, 10), 1)
    return img


def foliage(width_m: float, height_m: float, rng: np.random.Generator):
    """A tree crown: (BGR texture, alpha in {0, 1} float32). Leaves are random blobs."""
    w, h = _size(width_m, height_m)
    alpha = np.zeros((h, w), np.uint8)
    cv2.ellipse(alpha, (w // 2, h // 2), (w // 2 - 2, h // 2 - 2), 0, 0, 360, 255, -1)
    holes = noise(h, w, rng, (6, 20), (0.6, 0.4)) > 0.62
    alpha[holes] = 0
    green = np.array([rng.uniform(20, 60), rng.uniform(90, 160), rng.uniform(30, 80)], np.float32)
    n = noise(h, w, rng, (2, 6, 20), (0.4, 0.4, 0.2))[..., None]
    img = np.clip(green * (0.5 + n), 0, 255).astype(np.uint8)
    return img, (alpha > 0).astype(np.float32)


def trunk(width_m: float, height_m: float, rng: np.random.Generator) -> np.ndarray:
    w, h = _size(width_m, height_m)
    return _tinted(h, w, (40, 60, 80), rng, 25)


def road_tile(rng: np.random.Generator, tile_m: float = 4.0) -> np.ndarray:
    """Asphalt with grit and a dashed centre line segment."""
    w, h = _size(tile_m, tile_m)
    img = _tinted(h, w, (70, 70, 72), rng, 25)
    grit = rng.random((h, w)) < 0.02
    img[grit] = 140
    return img


def sidewalk_tile(rng: np.random.Generator, tile_m: float = 2.0) -> np.ndarray:
    """Paving slabs with joints and stains."""
    w, h = _size(tile_m, tile_m)
    img = _tinted(h, w, (150, 155, 160), rng, 30)
    step = PX_PER_M // 2
    for x in range(0, w, step):
        cv2.line(img, (x, 0), (x, h), (90, 95, 100), 1)
    for y in range(0, h, step):
        cv2.line(img, (0, y), (w, y), (90, 95, 100), 1)
    return img
