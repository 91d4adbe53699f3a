"""What the camera sees: visibility, pinhole boxes, goal events, and the per-frame visual feature.

Camera: OpenCV pinhole, 640x360 image, 120 degree horizontal field of view (an action camera's,
as in walking videos), 1.6 m above ground.

The visual feature of a frame is a fixed random projection (``SceneProjection``, one matrix drawn
from the benchmark seed and shared by every split) of a scene vector, plus Gaussian noise:
  * landmarks: sum over visible landmarks of latent(class, attributes, name) (x) basis(bearing,
    distance), a k x 21 block, each landmark faded in and out smoothly at the view's edges;
  * pedestrians in view: count and a bearing histogram weighted by nearness;
  * street geometry: distance to the next intersection ahead, whether the street goes on ahead /
    left / right there, the lateral offset from the street's centre line, heading vs the street;
  * facade appearance of the blocks on the left and right (a per-block style vector).
So a feature carries the kind of scene information a DINOv2 CLS feature does, entangled by the
projection, and the instruction's landmark can only be found by learning the cross-modal map.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from urbannav_jax.synth.city import STYLE_DIM, City, Concepts

IMAGE_W, IMAGE_H = 640, 360
HFOV = np.deg2rad(120.0)
FX = FY = (IMAGE_W / 2) / np.tan(HFOV / 2)
CX, CY = IMAGE_W / 2, IMAGE_H / 2
CAMERA_HEIGHT = 1.6  # metres
VIEW_RANGE = 60.0  # metres: landmarks farther away are not resolved
PEDESTRIAN_RANGE = 25.0
NEAR = 0.3  # metres, near plane of the box projection

BEARINGS = np.deg2rad([-54.0, -36.0, -18.0, 0.0, 18.0, 36.0, 54.0])  # bearing basis centres
BEARING_SIGMA = np.deg2rad(12.0)
RANGES = np.log([4.0, 14.0, 40.0])  # log-distance basis centres
RANGE_SIGMA = 0.6
REACH_BEARING = np.deg2rad(30.0)  # a goal is reached at the last frame it is this close to the view axis
INTERSECTION_BINS = np.array([0.0, 10.0, 20.0, 35.0, 55.0, 80.0])  # metres ahead
INTERSECTION_SIGMA = 8.0
STREET_DIM = len(INTERSECTION_BINS) + 7
PED_DIM = len(BEARINGS) + 1
# Block gains: the landmark block carries most of the energy, as objects dominate a CLS feature.
GAINS = {"landmarks": 3.0, "pedestrians": 2.0, "street": 2.5, "style": 2.0}


def egocentric(xz_F: np.ndarray, yaw_F: np.ndarray, pts_L: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F, L) forward and rightward coordinates of ground points in each camera's frame."""
    d = pts_L[None, :, :] - xz_F[:, None, :]  # (F, L, 2)
    s, c = np.sin(yaw_F)[:, None], np.cos(yaw_F)[:, None]
    return d[..., 0] * s + d[..., 1] * c, d[..., 0] * c - d[..., 1] * s


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))


def _facing(city: City, xz_F: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(F, L) the camera is on the street side of the landmark's facade (always for free ones)."""
    lm = city.landmarks
    d = xz_F[:, None, :] - lm.xz[idx][None]
    return lm.free[idx][None] | ((d * lm.normal[idx][None]).sum(-1) > 0.3)


def landmark_visibility(city: City, xz_F: np.ndarray, yaw_F: np.ndarray,
                        idx: np.ndarray | None = None) -> np.ndarray:
    """(F, L) soft visibility in [0, 1]: inside the field of view and range (faded over ~3 degrees
    and ~2 m at the borders) and not behind its own facade. ``idx`` selects landmarks."""
    lm = city.landmarks
    idx = np.arange(len(lm)) if idx is None else idx
    fwd, lat = egocentric(xz_F, yaw_F, lm.xz[idx])
    bearing, dist = np.arctan2(lat, fwd), np.hypot(fwd, lat)
    fade = _sigmoid((HFOV / 2 - np.abs(bearing)) / np.deg2rad(1.5)) * _sigmoid((VIEW_RANGE - dist) / 1.0)
    return fade * ((fwd > 0.5) & _facing(city, xz_F, idx))


def in_view(city: City, xz_F: np.ndarray, yaw_F: np.ndarray, idx: np.ndarray,
            max_bearing: float = REACH_BEARING) -> np.ndarray:
    """(F, L) bool: the landmark's centre is within ``max_bearing`` of the view axis, in range,
    in front of the camera and not behind its facade."""
    lm = city.landmarks
    fwd, lat = egocentric(xz_F, yaw_F, lm.xz[idx])
    ok = (fwd > 0.5) & (np.abs(np.arctan2(lat, fwd)) <= max_bearing) & (np.hypot(fwd, lat) <= VIEW_RANGE)
    return ok & _facing(city, xz_F, idx)


def project_boxes(city: City, idx: np.ndarray, xz_M: np.ndarray, yaw_M: np.ndarray) -> np.ndarray:
    """(M, 4) image boxes x1 y1 x2 y2 (clipped to the image) of landmarks ``idx`` (M,) seen from
    cameras (M, 2), (M,): the 8 corners of the landmark's box through the pinhole."""
    lm = city.landmarks
    n = lm.normal[idx]
    free = lm.free[idx]
    n = np.where(free[:, None], np.array([0.0, 1.0]), n)
    t = np.stack([n[:, 1], -n[:, 0]], axis=1)
    w, h = lm.size[idx, 0], lm.size[idx, 1]
    depth = np.where(free, w, 0.0)  # a facade is flat; a free-standing object as deep as wide
    su, sd = np.array([-1, 1, -1, 1]), np.array([-1, -1, 1, 1])
    ground = (lm.xz[idx][:, None] + t[:, None] * (su[None, :, None] * w[:, None, None] / 2)
              + n[:, None] * (sd[None, :, None] * depth[:, None, None] / 2))  # (M, 4, 2)
    d = ground - xz_M[:, None]
    s, c = np.sin(yaw_M)[:, None], np.cos(yaw_M)[:, None]
    fwd = np.maximum(d[..., 0] * s + d[..., 1] * c, NEAR)
    lat = d[..., 0] * c - d[..., 1] * s
    u = CX + FX * lat / fwd  # (M, 4), same for both heights
    v_base = CY + FY * CAMERA_HEIGHT / fwd  # image y grows downwards
    v_top = CY + FY * (CAMERA_HEIGHT - h[:, None]) / fwd
    box = np.stack([u.min(1), v_top.min(1), u.max(1), v_base.max(1)], axis=1)
    return np.clip(box, [0, 0, 0, 0], [IMAGE_W, IMAGE_H, IMAGE_W, IMAGE_H])


# ----------------------------------------------------------------------------- goal events


@dataclass(frozen=True)
class GoalEvent:
    """A landmark the walker reaches: the label key t_g and its label entry's geometry."""

    landmark: int
    t_g: int  # 1 Hz frame at which it is reached (see goal_events)
    distance: float  # metres from the walker to the landmark at t_g
    bbox: tuple[float, float, float, float]  # in the 640x360 frame at t_g


def goal_events(city: City, xz_P: np.ndarray, yaw_P: np.ndarray, pose_hz: int, *,
                radius: float, max_lag: float = 10.0, min_box: float = 4.0) -> list[GoalEvent]:
    """Every landmark passed within ``radius`` metres, with its goal time and label geometry.

    t_g is the last 1 Hz frame, at most ``max_lag`` seconds before the closest approach, in which
    the landmark's centre is within REACH_BEARING of the view axis: the moment the walker
    arrives at it, as a labeller looking at the frames would mark it. Ordered by (t_g, landmark).
    """
    lm = city.landmarks
    box = ((lm.xz >= xz_P.min(0) - radius) & (lm.xz <= xz_P.max(0) + radius)).all(1)
    cand = np.flatnonzero(box)
    d2 = ((xz_P[:, None, :] - lm.xz[cand][None]) ** 2).sum(-1)  # (P, n) squared metres
    close = d2.min(0) < radius**2
    near = cand[close]
    if near.size == 0:
        return []
    t_closest = d2[:, close].argmin(0) / pose_hz  # seconds
    xz_f, yaw_f = xz_P[::pose_hz], yaw_P[::pose_hz]
    frames = np.arange(xz_f.shape[0])
    seen = in_view(city, xz_f, yaw_f, near)  # (F, n)
    ok = seen & (frames[:, None] <= t_closest[None]) & (frames[:, None] >= t_closest[None] - max_lag)
    has = ok.any(0)
    t_g = np.where(has, frames.shape[0] - 1 - np.argmax(ok[::-1], axis=0), -1)
    idx, t_g = near[has], t_g[has]
    boxes = project_boxes(city, idx, xz_f[t_g], yaw_f[t_g])
    dist = np.linalg.norm(xz_f[t_g] - lm.xz[idx], axis=1)
    good = ((boxes[:, 2] - boxes[:, 0]) >= min_box) & ((boxes[:, 3] - boxes[:, 1]) >= min_box)
    order = np.lexsort((idx, t_g))
    return [GoalEvent(int(idx[i]), int(t_g[i]), float(dist[i]), tuple(float(x) for x in boxes[i]))
            for i in order if good[i]]


# ----------------------------------------------------------------------------- visual features


def _street_context(city: City, xz: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(F, STREET_DIM) the street the camera walks along, seen in its own heading."""
    s, c = np.sin(yaw), np.cos(yaw)
    along_z = np.abs(c) >= np.abs(s)
    along = np.where(along_z, xz[:, 1], xz[:, 0])  # coordinate along the walked street
    across = np.where(along_z, xz[:, 0], xz[:, 1])
    sign = np.where(along_z, np.sign(c), np.sign(s))  # walking towards larger coordinates?
    sign = np.where(sign == 0, 1.0, sign)
    out = np.zeros((len(xz), STREET_DIM))
    for axis_z in (True, False):
        m = along_z == axis_z
        if not m.any():
            continue
        cross_lines, own_lines = (city.zs, city.xs) if axis_z else (city.xs, city.zs)
        a, x, sg = along[m], across[m], sign[m]
        # Next cross street ahead, counting the one we are still inside as ahead.
        edge = a - city.road_half * sg
        j = np.where(sg > 0, np.searchsorted(cross_lines, edge, side="right"),  # first line > a - r
                     np.searchsorted(cross_lines, edge, side="left") - 1)  # last line < a + r
        exists = (j >= 0) & (j < len(cross_lines))
        jc = np.clip(j, 0, len(cross_lines) - 1)
        dist = np.where(exists, (cross_lines[jc] - a) * sg, 100.0)
        ahead = exists & np.where(sg > 0, jc < len(cross_lines) - 1, jc > 0)
        i = np.clip(np.searchsorted(own_lines, x), 1, len(own_lines) - 1)
        i = np.where(np.abs(own_lines[i - 1] - x) < np.abs(own_lines[i] - x), i - 1, i)  # nearest street
        # The right-hand side of travel, as a direction along the cross axis.
        right = sg if axis_z else -sg
        right_ok = exists & np.where(right > 0, i < len(own_lines) - 1, i > 0)
        left_ok = exists & np.where(right > 0, i > 0, i < len(own_lines) - 1)
        lateral = (x - own_lines[i]) * right  # metres right of the street's centre line
        street_yaw = np.where(axis_z, np.where(sg > 0, 0.0, np.pi), np.where(sg > 0, np.pi / 2, -np.pi / 2))
        rel = yaw[m] - street_yaw
        rbf = np.exp(-0.5 * ((dist[:, None] - INTERSECTION_BINS) / INTERSECTION_SIGMA) ** 2)
        inside = np.abs(dist) < city.facade_inset
        out[m] = np.concatenate([rbf, np.stack([ahead, left_ok, right_ok, lateral / 8.0, np.sin(rel),
                                                np.cos(rel), inside], axis=1)], axis=1)
    return out


def _facade_styles(city: City, xz: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(F, 2 * STYLE_DIM) style of the block 8 m to the left and to the right (zero over a street)."""
    right = np.stack([np.cos(yaw), -np.sin(yaw)], axis=1)
    nb = city.blocks
    out = []
    for side in (-1.0, 1.0):
        p = xz + side * 8.0 * right
        i = np.searchsorted(city.xs, p[:, 0]) - 1
        j = np.searchsorted(city.zs, p[:, 1]) - 1
        inside = (i >= 0) & (i < nb) & (j >= 0) & (j < nb)
        ic, jc = np.clip(i, 0, nb - 1), np.clip(j, 0, nb - 1)
        h = city.facade_inset
        inside &= (p[:, 0] > city.xs[ic] + h) & (p[:, 0] < city.xs[ic + 1] - h)
        inside &= (p[:, 1] > city.zs[jc] + h) & (p[:, 1] < city.zs[jc + 1] - h)
        out.append(np.where(inside[:, None], city.block_style[ic * nb + jc], 0.0))
    return np.concatenate(out, axis=1)


@dataclass(frozen=True)
class SceneProjection:
    """The fixed visual encoder: scene vector (S,) -> feature (d_v,) through one random matrix."""

    concepts: Concepts
    matrix: np.ndarray  # (S, d_v) float32

    @staticmethod
    def scene_dim(concepts: Concepts) -> int:
        return concepts.dim * len(BEARINGS) * len(RANGES) + PED_DIM + STREET_DIM + 2 * STYLE_DIM

    @staticmethod
    def draw(rng: np.random.Generator, concepts: Concepts, d_v: int) -> SceneProjection:
        s = SceneProjection.scene_dim(concepts)
        # Scaled so that typical street scenes give features of about unit RMS.
        return SceneProjection(concepts, (rng.normal(size=(s, d_v)) / np.sqrt(s / 3.0)).astype(np.float32))

    def scene(self, city: City, xz_F: np.ndarray, yaw_F: np.ndarray, clock_F: np.ndarray) -> np.ndarray:
        """(F, S) scene vectors of cameras at positions (F, 2), yaws (F,), city clock times (F,)."""
        lm = city.landmarks
        # Only landmarks that come within view range of the walk can contribute.
        lo, hi = xz_F.min(0) - VIEW_RANGE, xz_F.max(0) + VIEW_RANGE
        idx = np.flatnonzero(((lm.xz >= lo) & (lm.xz <= hi)).all(1))
        vis = landmark_visibility(city, xz_F, yaw_F, idx)  # (F, n)
        fwd, lat = egocentric(xz_F, yaw_F, lm.xz[idx])
        bearing, logr = np.arctan2(lat, fwd), np.log(np.maximum(np.hypot(fwd, lat), 0.5))
        b_bear = np.exp(-0.5 * ((bearing[..., None] - BEARINGS) / BEARING_SIGMA) ** 2)  # (F, n, 7)
        b_range = np.exp(-0.5 * ((logr[..., None] - RANGES) / RANGE_SIGMA) ** 2)  # (F, n, 3)
        prominence = np.clip(np.sqrt(lm.size[idx].prod(1)) / 6.0, 0.5, 2.0)
        weight = (vis * prominence)[..., None, None] * b_bear[..., :, None] * b_range[..., None, :]
        # explicit width: a view with no landmark in range has n = 0, where -1 cannot be inferred
        weight = weight.reshape(*vis.shape, len(BEARINGS) * len(RANGES)).transpose(0, 2, 1)  # (F, 7 * 3, n)
        latent = self.concepts.landmark_latent(lm)[idx]  # (n, k)
        lm_block = (weight @ latent).reshape(len(xz_F), -1)  # (F, 21 * k), basis-major

        peds = city.pedestrians.positions(clock_F)  # (F, Q, 2)
        d = peds - xz_F[:, None]
        s, c = np.sin(yaw_F)[:, None], np.cos(yaw_F)[:, None]
        pf, pl = d[..., 0] * s + d[..., 1] * c, d[..., 0] * c - d[..., 1] * s
        pb, pr = np.arctan2(pl, pf), np.hypot(pf, pl)
        seen = (pf > 0.5) & (np.abs(pb) < HFOV / 2) & (pr < PEDESTRIAN_RANGE)
        near = seen / (1.0 + pr / 5.0)
        bumps = np.exp(-0.5 * ((pb[..., None] - BEARINGS) / BEARING_SIGMA) ** 2)  # (F, Q, 7)
        ped_bear = np.einsum("fq,fqb->fb", near, bumps)
        ped_block = np.concatenate([seen.sum(1, keepdims=True) / 3.0, ped_bear], axis=1)

        return np.concatenate([
            GAINS["landmarks"] * lm_block,
            GAINS["pedestrians"] * ped_block,
            GAINS["street"] * _street_context(city, xz_F, yaw_F),
            GAINS["style"] * _facade_styles(city, xz_F, yaw_F),
        ], axis=1)

    def project(self, scene_NxS: np.ndarray) -> np.ndarray:
        """(N, d_v) float32 noiseless features. Project many frames at once: one large matrix
        product is ~20x cheaper than many small ones on a busy 2-core machine."""
        return scene_NxS.astype(np.float32) @ self.matrix

    def features(self, scene_FxS: np.ndarray, rng: np.random.Generator, noise: float) -> np.ndarray:
        """(F, d_v) float32: projected scene plus N(0, noise^2) per element."""
        return add_noise(self.project(scene_FxS), rng, noise)


def add_noise(features: np.ndarray, rng: np.random.Generator, noise: float) -> np.ndarray:
    """``features`` (float32) plus N(0, noise^2) per element, in place."""
    if noise > 0:
        features += noise * rng.standard_normal(size=features.shape, dtype=np.float32)
    return features
