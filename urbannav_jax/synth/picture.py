"""The picture the benchmark's camera takes: an (S, S, 3) uint8 RGB image of the same scene the
visual features describe, drawn with OpenCV on demand (about a millisecond a frame).

The image is the 640x360 pinhole camera of ``render``, center-cropped to 630x350 (the crop the
authors apply to their frames) and squeezed to S x S, so a landmark lands exactly on its label
box mapped by ``to_picture``. Drawn back to front in layers: sky and ground, the carriageways,
the block facades (back faces culled, far to near), the landmarks (far to near) and the
pedestrians. A landmark is drawn in its class's shape (``SHAPES``), its colour attribute as the
body, its material as the trim, and a mark for its detail, so the words of an instruction are
visible in the pixels.

Pure: the same (city, camera, clock, size) gives the same bytes.
"""

from __future__ import annotations

import cv2
import numpy as np

from urbannav_jax.synth import render
from urbannav_jax.synth.city import CLASSES, COLORS, DETAILS, MATERIALS, City

CROP_W, CROP_H = 630, 350  # the authors' centre crop of the 640x360 frame
_CROP_X0 = (render.IMAGE_W - CROP_W) / 2
_CROP_Y0 = (render.IMAGE_H - CROP_H) / 2
DRAW_RANGE = 150.0  # metres: facades farther away are not drawn
FACADE_HEIGHT = (8.0, 24.0)  # metres, spread by the block's style
PEDESTRIAN_HEIGHT, PEDESTRIAN_WIDTH = 1.7, 0.5

COLOR_RGB = {
    "red": (200, 40, 40), "green": (40, 160, 60), "blue": (40, 70, 200), "yellow": (230, 210, 40),
    "white": (245, 245, 245), "black": (20, 20, 20), "grey": (128, 128, 128), "brown": (120, 75, 35),
    "orange": (240, 140, 20), "purple": (130, 40, 160),
}
MATERIAL_RGB = {
    "brick": (165, 70, 50), "glass": (150, 205, 235), "stone": (180, 175, 160), "wooden": (150, 105, 60),
    "metal": (110, 120, 135), "marble": (235, 235, 228), "concrete": (165, 165, 165), "bronze": (175, 125, 50),
}
_BODY = np.array([COLOR_RGB[c] for c in COLORS], dtype=np.int64)
_TRIM = np.array([MATERIAL_RGB[m] for m in MATERIALS], dtype=np.int64)

# The silhouette of each class (one of a few shapes) and which band of it carries the trim.
SHAPES = {
    "bookstore": "shop", "cafe": "shop", "bakery": "shop", "pharmacy": "shop", "restaurant": "shop",
    "flower shop": "shop", "pub": "shop", "clothing store": "shop", "hardware store": "shop",
    "barber shop": "shop", "ice cream shop": "shop", "gym": "shop", "supermarket": "shop",
    "bank": "columns", "post office": "columns", "school": "columns", "library": "dome", "museum": "dome",
    "theater": "dome", "hotel": "tower", "office tower": "tower", "apartment building": "tower",
    "church": "spire", "cinema": "marquee", "mural": "mural", "fountain": "basin", "statue": "pillar",
    "monument": "pillar", "sculpture": "pillar", "clock tower": "clock", "bus stop": "kiosk",
    "newsstand": "kiosk", "phone booth": "kiosk",
}
assert set(SHAPES) == {c.name for c in CLASSES}, "every landmark class needs a shape"
_SHAPE_OF = tuple(SHAPES[c.name] for c in CLASSES)
# Classes that share a shape differ in where their trim band sits (fraction of the box height).
_BAND_OF = tuple(0.15 + 0.1 * (sum(SHAPES[d.name] == SHAPES[c.name] for d in CLASSES[:k]) % 6)
                 for k, c in enumerate(CLASSES))
_ROUND_DETAILS = {DETAILS.index(d) for d in ("with a large clock", "with a round window", "with a domed roof")}
_STRIPE_DETAILS = {DETAILS.index(d) for d in ("with a striped awning", "with neon signs", "with a mosaic")}

SKY_TOP, SKY_HORIZON = (95, 150, 215), (190, 215, 240)
GROUND_FAR, GROUND_NEAR = (150, 148, 140), (175, 172, 162)  # sidewalks and plazas
ROAD = (70, 72, 76)
CURB = (215, 215, 205)


class Camera:
    """The benchmark camera's intrinsics in the S x S picture."""

    def __init__(self, size: int):
        self.size = size
        self.sx, self.sy = size / CROP_W, size / CROP_H
        self.fx, self.fy = render.FX * self.sx, render.FY * self.sy
        self.cx, self.cy = (render.CX - _CROP_X0) * self.sx, (render.CY - _CROP_Y0) * self.sy


def to_picture(box_Mx4: np.ndarray, size: int) -> np.ndarray:
    """(M, 4) boxes x1 y1 x2 y2 in the 640x360 frame -> the same boxes in the S x S picture."""
    box = np.asarray(box_Mx4, dtype=np.float64)
    sx, sy = size / CROP_W, size / CROP_H
    return (box - [_CROP_X0, _CROP_Y0, _CROP_X0, _CROP_Y0]) * [sx, sy, sx, sy]


_BACKGROUNDS: dict[int, np.ndarray] = {}


def _background(cam: Camera) -> np.ndarray:
    bg = _BACKGROUNDS.get(cam.size)
    if bg is None:
        v = np.arange(cam.size, dtype=np.float64)[:, None]
        sky_t = np.clip(v / max(cam.cy, 1.0), 0, 1)
        ground_t = np.clip((v - cam.cy) / max(cam.size - cam.cy, 1.0), 0, 1)
        sky = (1 - sky_t) * SKY_TOP + sky_t * np.array(SKY_HORIZON)
        ground = (1 - ground_t) * GROUND_FAR + ground_t * np.array(GROUND_NEAR)
        rows = np.where(v < cam.cy, sky, ground)  # (S, 3)
        bg = _BACKGROUNDS[cam.size] = np.ascontiguousarray(
            np.broadcast_to(rows[:, None, :], (cam.size, cam.size, 3)).round().astype(np.uint8))
    return bg


def _to_camera(xz: np.ndarray, yaw: float, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forward and rightward metres of map ground points ``pts`` (..., 2)."""
    d0, d1 = pts[..., 0] - xz[0], pts[..., 1] - xz[1]
    s, c = np.sin(yaw), np.cos(yaw)
    return d0 * s + d1 * c, d0 * c - d1 * s


def _clip_near(fwd_PxK: np.ndarray, lat_PxK: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Clip P convex ground polygons (K vertices, in order) to ``fwd >= NEAR`` (Sutherland-Hodgman
    against one plane, vectorised): (P, 2K) fwd, lat of the candidate output vertices and their
    (P, 2K) keep mask, in polygon order."""
    near = render.NEAR
    f0, l0 = fwd_PxK, lat_PxK
    f1, l1 = np.roll(f0, -1, axis=1), np.roll(l0, -1, axis=1)
    in0, in1 = f0 >= near, f1 >= near
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(in0 != in1, (near - f0) / (f1 - f0), 0.0)
    fc, lc = np.full_like(f0, near), l0 + t * (l1 - l0)
    fwd = np.stack([f0, fc], axis=2).reshape(len(f0), -1)
    lat = np.stack([l0, lc], axis=2).reshape(len(f0), -1)
    keep = np.stack([in0, in0 != in1], axis=2).reshape(len(f0), -1)
    return fwd, lat, keep


def _ground_to_image(cam: Camera, fwd: np.ndarray, lat: np.ndarray, height: float | np.ndarray = 0.0):
    u = cam.cx + cam.fx * lat / fwd
    v = cam.cy + cam.fy * (render.CAMERA_HEIGHT - height) / fwd
    return u, v


def _poly(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.stack([u, v], axis=-1).round().astype(np.int32)


def _street_corners(city: City) -> np.ndarray:
    """(P, 4, 2) ground corners of every carriageway (a cache on the frozen City)."""
    cached = getattr(city, "_picture_streets", None)
    if cached is None:
        r = city.road_half
        lo_x, hi_x = city.xs[0] - r, city.xs[-1] + r
        lo_z, hi_z = city.zs[0] - r, city.zs[-1] + r
        rect = np.asarray([(x - r, lo_z, x + r, hi_z) for x in city.xs] +
                          [(lo_x, z - r, hi_x, z + r) for z in city.zs])  # (P, 4) x0 z0 x1 z1
        cached = np.stack([rect[:, [0, 1]], rect[:, [2, 1]], rect[:, [2, 3]], rect[:, [0, 3]]], axis=1)
        object.__setattr__(city, "_picture_streets", cached)
    return cached


def _draw_roads(img: np.ndarray, cam: Camera, city: City, xz: np.ndarray, yaw: float) -> None:
    corners = _street_corners(city)
    fwd, lat = _to_camera(xz, yaw, corners)
    fwd, lat, keep = _clip_near(fwd, lat)
    u, v = _ground_to_image(cam, np.maximum(fwd, render.NEAR), lat)
    # Cull streets with nothing in front of the camera or entirely left / right of the picture.
    big = 1e9
    in_front = keep.sum(1) >= 3
    left = np.where(keep, u, big).min(1) < cam.size
    right = np.where(keep, u, -big).max(1) >= 0
    pts = _poly(u, v)
    polys = [np.ascontiguousarray(pts[p][keep[p]]) for p in np.flatnonzero(in_front & left & right)]
    for poly in polys:
        cv2.fillConvexPoly(img, poly, ROAD)
    cv2.polylines(img, polys, True, CURB, 1)  # curbs: the streets' edges


def _block_walls(city: City) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Facade walls of every block: (W, 2, 2) ends, (W, 2) outward normals, (W,) heights, (W, 3) RGB."""
    cached = getattr(city, "_picture_walls", None)
    if cached is not None:
        return cached
    nb, h = city.blocks, city.facade_inset
    ends, normals, heights, colours = [], [], [], []
    style = city.block_style
    for i in range(nb):
        for j in range(nb):
            x0, x1, z0, z1 = city.xs[i] + h, city.xs[i + 1] - h, city.zs[j] + h, city.zs[j + 1] - h
            st = style[i * nb + j]
            height = FACADE_HEIGHT[0] + (FACADE_HEIGHT[1] - FACADE_HEIGHT[0]) * (0.5 + 0.5 * np.tanh(2 * st[0]))
            rgb = np.clip(150 + 60 * np.tanh(2 * st[1:4]), 60, 230)
            for a, b, n, shade in (((x0, z0), (x1, z0), (0, -1), 1.0), ((x1, z0), (x1, z1), (1, 0), 0.85),
                                   ((x1, z1), (x0, z1), (0, 1), 0.95), ((x0, z1), (x0, z0), (-1, 0), 0.8)):
                ends.append((a, b))
                normals.append(n)
                heights.append(height)
                colours.append(rgb * shade)
    out = (np.asarray(ends, dtype=np.float64), np.asarray(normals, dtype=np.float64),
           np.asarray(heights), np.asarray(colours).round().astype(np.int64))
    object.__setattr__(city, "_picture_walls", out)  # a derived cache on the frozen City
    return out


def _draw_facades(img: np.ndarray, cam: Camera, city: City, xz: np.ndarray, yaw: float) -> None:
    ends, normals, heights, colours = _block_walls(city)
    mid = ends.mean(axis=1)
    facing = ((xz - mid) * normals).sum(1) > 0  # the camera is on the street side of the wall
    near = np.abs(mid - xz).max(1) < DRAW_RANGE
    sel = np.flatnonzero(facing & near)
    if sel.size == 0:
        return
    fwd, lat = _to_camera(xz, yaw, ends[sel])  # (W, 2)
    ok = fwd.max(1) >= render.NEAR
    sel, fwd, lat = sel[ok], fwd[ok], lat[ok]
    # Clip each wall's ground segment to the near plane.
    f0, f1, l0, l1 = fwd[:, 0], fwd[:, 1], lat[:, 0], lat[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(f0 != f1, (render.NEAR - f0) / (f1 - f0), 0.0)
    lc = l0 + t * (l1 - l0)
    l0, f0 = np.where(f0 < render.NEAR, lc, l0), np.maximum(f0, render.NEAR)
    l1, f1 = np.where(f1 < render.NEAR, lc, l1), np.maximum(f1, render.NEAR)
    h = heights[sel]
    u0, vb0 = _ground_to_image(cam, f0, l0)
    _, vt0 = _ground_to_image(cam, f0, l0, h)
    u1, vb1 = _ground_to_image(cam, f1, l1)
    _, vt1 = _ground_to_image(cam, f1, l1, h)
    quads = _poly(np.stack([u0, u1, u1, u0], 1), np.stack([vb0, vb1, vt1, vt0], 1))
    depth = np.hypot((f0 + f1) / 2, (l0 + l1) / 2)
    for k in np.argsort(-depth, kind="stable"):
        cv2.fillConvexPoly(img, quads[k], tuple(int(c) for c in colours[sel[k]]))


def _rgb(a: np.ndarray) -> tuple[int, int, int]:
    return int(a[0]), int(a[1]), int(a[2])


def _draw_landmark(img: np.ndarray, box: np.ndarray, shape: str, band: float, body, trim, detail: int) -> None:
    x1, y1, x2, y2 = (int(round(v)) for v in box)
    w, h = x2 - x1, y2 - y1
    if w < 1 or h < 1:
        return
    cx = (x1 + x2) // 2
    yb = y1 + int(band * h)  # the trim band's top
    bh = max(1, h // 8)
    if shape in ("shop", "marquee", "columns", "tower", "mural"):
        cv2.rectangle(img, (x1, y1), (x2, y2), body, -1)
        cv2.rectangle(img, (x1, yb), (x2, yb + bh), trim, -1)
        if shape == "shop":  # a door
            cv2.rectangle(img, (cx - w // 10, y2 - h // 3), (cx + w // 10, y2), trim, -1)
        elif shape == "marquee":  # a sign board above the entrance
            cv2.rectangle(img, (x1, y2 - h // 2), (x2, y2 - h // 3), trim, -1)
            cv2.rectangle(img, (x1 + w // 4, y2 - h // 3), (x2 - w // 4, y2), (30, 30, 30), -1)
        elif shape == "columns":
            for k in range(1, 5):
                xk = x1 + k * w // 5
                cv2.line(img, (xk, yb + bh), (xk, y2), trim, max(1, w // 30))
        elif shape == "tower":  # floors
            for k in range(1, 6):
                yk = y1 + k * h // 6
                cv2.line(img, (x1, yk), (x2, yk), trim, 1)
        else:  # mural: a diagonal stripe
            cv2.line(img, (x1, y2), (x2, y1), trim, max(1, w // 8))
    elif shape in ("dome", "spire"):
        top = y1 + h // 3
        cv2.rectangle(img, (x1, top), (x2, y2), body, -1)
        cv2.rectangle(img, (x1, max(top, yb)), (x2, max(top, yb) + bh), trim, -1)
        if shape == "dome":
            cv2.ellipse(img, (cx, top), (max(1, w // 3), max(1, h // 3)), 0, 180, 360, trim, -1)
        else:
            cv2.fillConvexPoly(img, np.array([[cx - w // 6, top], [cx + w // 6, top], [cx, y1]], np.int32), trim)
    elif shape == "basin":
        cv2.ellipse(img, (cx, y2 - h // 4), (max(1, w // 2), max(1, h // 4)), 0, 0, 360, body, -1)
        cv2.rectangle(img, (cx - max(1, w // 10), y1), (cx + max(1, w // 10), y2 - h // 4), trim, -1)
    elif shape in ("pillar", "clock"):
        cv2.rectangle(img, (x1, y2 - h // 6), (x2, y2), trim, -1)  # pedestal
        cv2.rectangle(img, (cx - max(1, w // 4), y1), (cx + max(1, w // 4), y2 - h // 6), body, -1)
        if shape == "clock":
            cv2.circle(img, (cx, y1 + h // 6), max(1, w // 4), (250, 250, 250), -1)
    else:  # kiosk: a roof over an open box
        cv2.rectangle(img, (x1, y1 + h // 5), (x2, y2), body, -1)
        cv2.rectangle(img, (x1 + max(1, w // 8), y1 + h // 3), (x2 - max(1, w // 8), y2 - h // 6), trim, -1)
        cv2.rectangle(img, (x1, y1), (x2, y1 + h // 5), trim, -1)
    if detail in _ROUND_DETAILS:
        cv2.circle(img, (cx, y1 + h // 4), max(1, min(w, h) // 8), (250, 250, 250), -1)
    elif detail in _STRIPE_DETAILS:
        step = max(2, w // 6)
        for xk in range(x1, x2, 2 * step):
            cv2.rectangle(img, (xk, yb), (min(xk + step, x2), yb + bh), (250, 250, 250), -1)


def visible_landmarks(city: City, xz: np.ndarray, yaw: float, min_visibility: float = 0.5) -> np.ndarray:
    """Indices of the landmarks drawn from camera (xz, yaw): in view, in range, facing it."""
    lm = city.landmarks
    lo, hi = xz - render.VIEW_RANGE, xz + render.VIEW_RANGE
    cand = np.flatnonzero(((lm.xz >= lo) & (lm.xz <= hi)).all(1))
    if cand.size == 0:
        return cand
    vis = render.landmark_visibility(city, xz[None], np.array([yaw]), cand)[0]
    return cand[vis >= min_visibility]


def _draw_landmarks(img: np.ndarray, cam: Camera, city: City, xz: np.ndarray, yaw: float) -> None:
    idx = visible_landmarks(city, xz, yaw)
    if idx.size == 0:
        return
    lm = city.landmarks
    boxes = to_picture(render.project_boxes(city, idx, np.repeat(xz[None], len(idx), 0),
                                            np.full(len(idx), yaw)), cam.size)
    depth = np.hypot(*(lm.xz[idx] - xz).T)
    for k in np.argsort(-depth, kind="stable"):
        i = idx[k]
        c = int(lm.cls[i])
        _draw_landmark(img, boxes[k], _SHAPE_OF[c], _BAND_OF[c], _rgb(_BODY[lm.color[i]]),
                       _rgb(_TRIM[lm.material[i]]), int(lm.detail[i]))


def _draw_pedestrians(img: np.ndarray, cam: Camera, city: City, xz: np.ndarray, yaw: float, clock: float) -> None:
    peds = city.pedestrians.positions(np.array([clock]))[0]  # (Q, 2)
    if peds.size == 0:
        return
    fwd, lat = _to_camera(xz, yaw, peds)
    in_fov = np.abs(np.arctan2(lat, fwd)) < render.HFOV / 2
    q = np.flatnonzero((fwd > 0.5) & in_fov & (np.hypot(fwd, lat) < render.PEDESTRIAN_RANGE))
    if q.size == 0:
        return
    f, side = fwd[q], lat[q]
    u, vb = _ground_to_image(cam, f, side)
    _, vt = _ground_to_image(cam, f, side, PEDESTRIAN_HEIGHT)
    half = cam.fx * PEDESTRIAN_WIDTH / 2 / f
    for k in np.argsort(-f, kind="stable"):
        x, top, bot, hw = int(round(u[k])), int(round(vt[k])), int(round(vb[k])), max(1, int(round(half[k])))
        shade = 40 + (int(q[k]) * 37) % 120  # clothes vary by person
        head = max(1, (bot - top) // 8)
        cv2.rectangle(img, (x - hw, top + 2 * head), (x + hw, bot), (shade, shade // 2 + 30, 90), -1)
        cv2.circle(img, (x, top + head), head, (205, 165, 135), -1)


def draw_frame(city: City, xz: np.ndarray, yaw: float, clock: float, size: int = 224) -> np.ndarray:
    """(size, size, 3) uint8 RGB picture from a camera at map position ``xz`` (2,), heading
    ``yaw`` (faces (sin, cos)), at city clock time ``clock`` (pedestrians move with it)."""
    cam = Camera(int(size))
    xz = np.asarray(xz, dtype=np.float64)
    yaw = float(yaw)
    img = _background(cam).copy()
    _draw_roads(img, cam, city, xz, yaw)
    _draw_facades(img, cam, city, xz, yaw)
    _draw_landmarks(img, cam, city, xz, yaw)
    _draw_pedestrians(img, cam, city, xz, yaw, float(clock))
    return img
