"""Human-like walks through a city, routed to goal landmarks, and their DPVO-style pose rows.

A walk is planned as a chain of goals. At the end of each sidewalk edge the walker picks the next
goal among the landmarks it can see from about 15 m before the corner (a direction first, uniformly,
then a landmark in it), and follows the cheapest sidewalk route to it, never turning back on the spot. So every
turn at an intersection is decided by a named landmark: a policy must read the instruction to
know which way the path bends.

Kinematics: the route polyline is resampled densely and smoothed (corners become ~5 s turns), the
walker drifts slowly across the sidewalk, walks at 1.2-1.5 m/s with slow variation and slows in
turns; the camera yaw follows the path tangent plus a small head sway. Poses are sampled at 5 Hz.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from urbannav_jax.synth import render
from urbannav_jax.synth.city import City

POSE_HZ = 5
DENSE_STEP = 0.2  # metres between samples of the dense path
CORNER_SIGMA = 2.5  # metres, Gaussian smoothing of the route: rounds corners into arcs
LOOKAHEAD = 15.0  # metres before a corner from where the next goal is chosen by sight
GOAL_ROUTE = (8.0, 130.0)  # route cost range (metres) of a goal candidate


@dataclass(frozen=True)
class Walk:
    """A walk in map coordinates, sampled at POSE_HZ."""

    t: np.ndarray  # (P,) seconds from the clip start
    xz: np.ndarray  # (P, 2) true camera ground positions, map frame
    yaw: np.ndarray  # (P,) camera yaw, radians (faces (sin, cos)), unwrapped
    clock: float  # city clock at t = 0 (pedestrians move on it)
    goals: tuple[int, ...]  # the landmarks the route was planned to, in order

    def frames(self) -> tuple[np.ndarray, np.ndarray]:
        """(F, 2) positions and (F,) yaws of the 1 Hz frames (pose rows 0, 5, 10, ...)."""
        return self.xz[::POSE_HZ], self.yaw[::POSE_HZ]


def _kernel(sigma: float, radius: int) -> np.ndarray:
    k = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    return k / k.sum()


def _smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian filter (sigma in samples) along axis 0; odd reflection at the ends keeps straight
    ends straight instead of pulling them towards a constant."""
    if sigma <= 0:
        return x
    r = min(int(np.ceil(4 * sigma)), x.shape[0] - 1)
    k = _kernel(sigma, r)
    xp = np.pad(x, [(r, r)] + [(0, 0)] * (x.ndim - 1), mode="reflect", reflect_type="odd")
    cols = xp.reshape(xp.shape[0], -1).T
    return np.stack([np.convolve(c, k, mode="valid") for c in cols], axis=1).reshape(x.shape)


def smooth_noise(rng: np.random.Generator, n: int, corr: float, std: float) -> np.ndarray:
    """(n,) stationary Gaussian noise with correlation length ``corr`` samples and std ``std``."""
    if corr <= 0:
        return std * rng.normal(size=n)
    pad = int(np.ceil(4 * corr))
    s = _smooth(rng.normal(size=n + 2 * pad), corr)[pad: pad + n]  # edges discarded
    return std * s / np.sqrt((_kernel(corr, pad) ** 2).sum())  # filtered unit noise has var sum(k^2)


# ----------------------------------------------------------------------------- routing


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _costs_from(city: City, b: int, came_from: int) -> tuple[np.ndarray, np.ndarray]:
    """(N,) cheapest cost from node b to every node without first stepping back to ``came_from``,
    and (N,) the first node taken (b itself for b)."""
    nb = city.neighbours(b)
    nb = nb[nb[:, 0] != came_from]
    step = city.edge_len[nb[:, 1]][:, None] + city.route_cost[nb[:, 0]]  # (n, N)
    first = np.argmin(step, axis=0)
    cost = step[first, np.arange(step.shape[1])]
    first_node = nb[first, 0]
    cost[b], first_node[b] = 0.0, b
    return cost, first_node


def _goal_options(city: City, a: int, b: int, viewpoint: np.ndarray) -> tuple[np.ndarray, ...]:
    """For every landmark: cost to pass it from node b (arriving from a), its entry and exit nodes,
    and whether it is visible from ``viewpoint`` facing along a -> b."""
    lm = city.landmarks
    cost_b, first = _costs_from(city, b, a)
    p, q = city.edges[lm.edge, 0], city.edges[lm.edge, 1]
    via_p = cost_b[p] + lm.along  # enter the landmark's edge at p, walk towards q
    via_q = cost_b[q] + (city.edge_len[lm.edge] - lm.along)
    enter_p = via_p <= via_q
    cost = np.where(enter_p, via_p, via_q)
    entry, exit_ = np.where(enter_p, p, q), np.where(enter_p, q, p)
    cur = city.edge_between(a, b)
    cost = np.where(lm.edge == cur, np.inf, cost)  # on the current edge: passed anyway or behind
    # An entry at b whose exit is a would turn back along the current edge: excluded above.
    d = _unit(city.nodes[b] - city.nodes[a])
    yaw = np.arctan2(d[0], d[1])
    vis = render.landmark_visibility(city, viewpoint[None], np.array([yaw]))[0] > 0.5
    return cost, entry, exit_, vis, first


def _choose_goal(city: City, rng: np.random.Generator, b: int, heading: np.ndarray, pick: np.ndarray,
                 entry: np.ndarray, exit_: np.ndarray, first: np.ndarray) -> int:
    """A direction at corner b first (left, straight or right, uniformly among those with a
    candidate), then a landmark in it. Balanced directions keep what the walker does at the corner
    unpredictable from the view alone: only the instruction tells which way the goal lies."""
    nxt = np.where(entry == b, exit_, first[entry])  # the node after b: the way taken at the corner
    step = city.nodes[nxt] - city.nodes[b]
    step = step / np.maximum(np.linalg.norm(step, axis=-1, keepdims=True), 1e-9)
    cross = heading[0] * step[:, 1] - heading[1] * step[:, 0]
    side = np.where(step @ heading > 0.7, 0, np.where(cross > 0, 1, 2))
    sides = np.unique(side[pick])
    chosen = sides[rng.integers(0, len(sides))]
    candidates = np.flatnonzero(pick & (side == chosen))
    return int(candidates[rng.integers(0, len(candidates))])


def _plan(city: City, rng: np.random.Generator, length: float) -> tuple[np.ndarray, tuple[int, ...]]:
    """A route polyline (V, 2) of at least ``length`` metres and the goal landmarks it serves."""
    e = int(rng.integers(0, city.num_faces))  # start somewhere along a sidewalk, mid-block
    a, b = (int(v) for v in city.edges[e])
    if rng.random() < 0.5:
        a, b = b, a
    start = city.nodes[a] + rng.uniform(0.15, 0.85) * (city.nodes[b] - city.nodes[a])
    points = [start, city.nodes[b]]
    total = float(np.linalg.norm(city.nodes[b] - start))
    to_corner = total
    goals: list[int] = []
    while total < length:
        heading = _unit(city.nodes[b] - city.nodes[a])
        viewpoint = city.nodes[b] - heading * min(LOOKAHEAD, to_corner)
        cost, entry, exit_, vis, first = _goal_options(city, a, b, viewpoint)
        ok = (cost >= GOAL_ROUTE[0]) & (cost <= GOAL_ROUTE[1])
        ok[np.asarray(goals, dtype=np.int64)] = False
        pick = ok & vis if (ok & vis).any() else ok
        if pick.any():
            g = _choose_goal(city, rng, b, heading, pick, entry, exit_, first)
            goals.append(g)
            en = int(entry[g])
            # The first step obeys _costs_from's no-turning-back rule; the rest is the cheapest route.
            route = [b] if en == b else [b] + city.route(int(first[en]), en)
            route.append(int(exit_[g]))
        else:  # nowhere to go (a tiny city): on to any neighbour but back
            nb = city.neighbours(b)
            nb = nb[nb[:, 0] != a] if (nb[:, 0] != a).any() else nb
            route = [b, int(nb[rng.integers(0, len(nb)), 0])]
        for u, v in zip(route[:-1], route[1:]):
            points.append(city.nodes[v])
            total += float(np.linalg.norm(city.nodes[v] - city.nodes[u]))
        a, b = route[-2], route[-1]
        to_corner = float(np.linalg.norm(city.nodes[b] - city.nodes[a]))
    return np.asarray(points), tuple(goals)


# ----------------------------------------------------------------------------- kinematics


def _densify(points: np.ndarray, step: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.r_[True, seg > 1e-6]
    points, seg = points[keep], seg[seg > 1e-6]
    s = np.r_[0.0, np.cumsum(seg)]
    grid = np.arange(0.0, s[-1], step)
    return np.stack([np.interp(grid, s, points[:, 0]), np.interp(grid, s, points[:, 1])], axis=1)


def walking_line(points: np.ndarray) -> np.ndarray:
    """(N, 2) the dense path a walker follows along a route polyline before it wanders: sampled
    every DENSE_STEP metres, corners rounded by the CORNER_SIGMA Gaussian."""
    return _smooth(_densify(points, DENSE_STEP), CORNER_SIGMA / DENSE_STEP)


def path_geometry(path: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(arclength (N,) metres, unwrapped heading (N,) radians, smoothed curvature (N,) 1/m) of a
    dense path."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s_path = np.r_[0.0, np.cumsum(seg)]
    heading = np.unwrap(np.arctan2(np.gradient(path[:, 0]), np.gradient(path[:, 1])))
    ds = np.maximum(np.gradient(s_path), 1e-3)  # ~DENSE_STEP; guarded against a stalled sample
    curvature = _smooth(np.abs(np.gradient(heading)) / ds, 1.0 / DENSE_STEP)
    return s_path, heading, curvature


def turn_slowdown(curvature: np.ndarray) -> np.ndarray:
    """What a walker's speed is divided by at each curvature (1/m): slower in the turns."""
    return 1.0 + 0.8 * curvature


def simulate_walk(city: City, rng: np.random.Generator, duration_s: int) -> Walk:
    """One walk of ``duration_s`` seconds (P = duration_s * POSE_HZ poses)."""
    n = duration_s * POSE_HZ
    dt = 1.0 / POSE_HZ
    v0 = rng.uniform(1.2, 1.5)
    points, goals = _plan(city, rng, length=duration_s * 2.0 + 30.0)  # > the fastest walk's length

    path = walking_line(points)
    tangent = _unit(np.gradient(path, axis=0))
    normal = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)  # right of travel
    wander = smooth_noise(rng, len(path), 10.0 / DENSE_STEP, 0.2 * city.sidewalk / 2)
    path = path + normal * np.clip(wander, -0.4 * city.sidewalk, 0.4 * city.sidewalk)[:, None]

    s_path, heading, curvature = path_geometry(path)

    # Speed: slow variation around v0, slower in turns; two fixed-point passes over s(t).
    base = v0 * (1.0 + smooth_noise(rng, n, 8.0 * POSE_HZ, 0.07))
    s = np.r_[0.0, np.cumsum(base[:-1] * dt)]
    for _ in range(2):
        v = base / turn_slowdown(np.interp(s, s_path, curvature))
        s = np.r_[0.0, np.cumsum(v[:-1] * dt)]
    if s[-1] > s_path[-1]:
        raise RuntimeError(f"{city.name}: planned route ({s_path[-1]:.0f} m) shorter than the walk")

    xz = np.stack([np.interp(s, s_path, path[:, 0]), np.interp(s, s_path, path[:, 1])], axis=1)
    sway = smooth_noise(rng, n, 1.0 * POSE_HZ, np.deg2rad(2.0))  # the head looks around a little
    yaw = np.interp(s, s_path, heading) + sway
    return Walk(t=np.arange(n) * dt, xz=xz, yaw=yaw, clock=float(rng.uniform(0, 10_000)), goals=goals)


# ----------------------------------------------------------------------------- pose rows


def yaw_quaternion(yaw: np.ndarray) -> np.ndarray:
    """(P, 4) [qx qy qz qw] of a rotation by ``yaw`` about the camera's y (down) axis: the camera
    z axis (forward) maps to (sin yaw, 0, cos yaw), x (right) to (cos yaw, 0, -sin yaw)."""
    h = 0.5 * np.asarray(yaw)
    z = np.zeros_like(h)
    return np.stack([z, np.sin(h), z, np.cos(h)], axis=-1)


def clip_frame_positions(walk: Walk, xz_Nx2: np.ndarray) -> np.ndarray:
    """(N, 3) map ground points in the walk's first camera frame (x right, y down = 0, z forward):
    ``R0^T (p - p0)``, the frame DPVO expresses every pose in."""
    yaw0 = walk.yaw[0]
    d = np.asarray(xz_Nx2, dtype=np.float64).reshape(-1, 2) - walk.xz[0]
    x = d[:, 0] * np.cos(yaw0) - d[:, 1] * np.sin(yaw0)  # onto the first right axis
    z = d[:, 0] * np.sin(yaw0) + d[:, 1] * np.cos(yaw0)  # onto the first forward axis
    return np.stack([x, np.zeros_like(x), z], axis=1)


def dpvo_poses(walk: Walk, rng: np.random.Generator, *, vo_noise: float, vo_drift: float) -> np.ndarray:
    """(P, 7) rows ``x y z qx qy qz qw`` relative to the first camera pose, as DPVO writes them.

    The first camera frame is the world frame (OpenCV axes: x right, y down, z forward), so a
    later position is ``R0^T (p - p0)`` and a later rotation the yaw difference about y. VO-like
    errors: a random walk of std ``vo_drift`` metres after one second (growing with sqrt(t)) plus
    white noise of std ``vo_noise`` metres; both are zero at the first row, which stays the origin.
    """
    pos = clip_frame_positions(walk, walk.xz)
    n = len(pos)
    if vo_drift > 0:
        steps = rng.normal(0.0, vo_drift * np.sqrt(1.0 / POSE_HZ), size=(n, 3))
        steps[0] = 0.0
        pos = pos + np.cumsum(steps, axis=0)
    if vo_noise > 0:
        white = rng.normal(0.0, vo_noise, size=(n, 3))
        white[0] = 0.0
        pos = pos + white
    return np.concatenate([pos, yaw_quaternion(walk.yaw - walk.yaw[0])], axis=1)
