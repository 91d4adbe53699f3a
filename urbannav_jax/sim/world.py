"""The simulated body in a procedural city: unicycle motion, collisions, and what its camera sees.

Map frame as in ``synth.city``: ground plane ``(x, z)`` metres, a yaw ``psi`` faces
``(sin psi, cos psi)`` and an increasing ``psi`` turns to the right. The controller's robot frame
(REP 103: x forward, y left, yaw counter-clockwise) is ``(X, Y, yaw) = (z, -x, -psi)``: at
``psi = 0`` the robot faces map +z and its left is map -x. ``to_pose2d`` / ``from_pose2d`` convert.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from urbannav_jax.runtime.controller import Command, Pose2D
from urbannav_jax.synth.build import Encoders
from urbannav_jax.synth.city import City
from urbannav_jax.synth.render import add_noise


class State(NamedTuple):
    """The body's true pose on the map at city clock ``clock`` (seconds)."""

    xz: np.ndarray  # (2,) metres
    psi: float  # yaw, radians (faces (sin psi, cos psi))
    clock: float


def to_pose2d(xz: np.ndarray, psi: float) -> Pose2D:
    return Pose2D(float(xz[1]), -float(xz[0]), -float(psi))


def from_pose2d(p: Pose2D) -> tuple[np.ndarray, float]:
    return np.array([-p.y, p.x], dtype=np.float64), -float(p.yaw)


def relative_to(p: np.ndarray, origin: np.ndarray, yaw: float, scale: float) -> np.ndarray:
    """Map points -> [x right, z forward] of the camera at (origin, yaw), in units of ``scale``
    metres (the policy's step units with the walk's mean 1 Hz step)."""
    d = p - origin
    s, c = np.sin(yaw), np.cos(yaw)
    return np.stack([d[..., 0] * c - d[..., 1] * s, d[..., 0] * s + d[..., 1] * c], -1) / scale


def from_relative(q: np.ndarray, origin: np.ndarray, yaw: float, scale: float) -> np.ndarray:
    """``relative_to`` inverted: [x right, z forward] points in ``scale`` metres -> world xz."""
    s, c = np.sin(yaw), np.cos(yaw)
    return origin + scale * np.stack([q[..., 0] * c + q[..., 1] * s, -q[..., 0] * s + q[..., 1] * c], -1)


def unicycle(xz: np.ndarray, psi: float, command: Command, dt: float) -> tuple[np.ndarray, float]:
    """The pose after driving ``command`` (linear m/s, angular rad/s CCW = left) for ``dt`` seconds:
    the exact circular arc (a straight line when the angular rate is ~0)."""
    xz_K, psi_K = unicycle_many(np.asarray(xz, dtype=np.float64)[None], np.array([float(psi)]),
                                np.array([float(command.linear)]), np.array([float(command.angular)]), dt)
    return xz_K[0], float(psi_K[0])


def unicycle_many(xz_Kx2: np.ndarray, psi_K: np.ndarray, v_K: np.ndarray, w_K: np.ndarray,
                  dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``unicycle`` for K bodies at once, each with its own linear and angular rate."""
    dpsi = -w_K * dt  # a left turn (w > 0) decreases psi
    straight = np.abs(dpsi) < 1e-9
    w_safe = np.where(straight, 1.0, w_K)
    fwd = np.where(straight, v_K * dt, v_K / w_safe * np.sin(w_K * dt))
    right = np.where(straight, 0.0, -v_K / w_safe * (1.0 - np.cos(w_K * dt)))
    s, c = np.sin(psi_K), np.cos(psi_K)
    return xz_Kx2 + np.stack([fwd * s + right * c, fwd * c - right * s], axis=1), psi_K + dpsi


def hits_building(city: City, xz: np.ndarray, radius: float) -> bool:
    """Whether a disc of ``radius`` at ``xz`` overlaps a building (a block's interior inside its
    facades; the sidewalks, streets and crosswalks are open ground)."""
    x, z = float(xz[0]), float(xz[1])
    i = int(np.searchsorted(city.xs, x)) - 1
    j = int(np.searchsorted(city.zs, z)) - 1
    if not (0 <= i < city.blocks and 0 <= j < city.blocks):
        return False  # outside the grid: open ground
    h = city.facade_inset - radius
    return (city.xs[i] + h < x < city.xs[i + 1] - h) and (city.zs[j] + h < z < city.zs[j + 1] - h)


def hit_pedestrian(city: City, xz: np.ndarray, clock: float, distance: float) -> int:
    """Index of a pedestrian closer than ``distance`` (the two body radii) at ``clock``, or -1."""
    if len(city.pedestrians.speed) == 0:
        return -1
    p = city.pedestrians.positions(np.array([clock]))[0]
    d = np.linalg.norm(p - np.asarray(xz)[None], axis=1)
    k = int(np.argmin(d))
    return k if d[k] < distance else -1


FADE_MARGIN_M = 15.0  # beyond VIEW_RANGE + this, a landmark's fade-out is below 1e-6: nothing


def observe(enc: Encoders, city: City, xz: np.ndarray, psi: float, clock: float,
            rng: np.random.Generator | None, noise: float, extent: np.ndarray | None = None) -> np.ndarray:
    """(d_v,) float32 visual feature of one camera pose, computed as the benchmark computes its
    stored frames (``SceneProjection.scene`` -> ``project`` -> ``add_noise`` with the feature
    noise std): the same renderer, the same fixed projection, the same noise model.

    ``scene`` only considers landmarks inside the box of all the frames it is given, widened by
    VIEW_RANGE, and a landmark's visibility fades out smoothly over the last metres of that range.
    So a stored frame depends on its walk's extent by the faint contributions of landmarks just
    past VIEW_RANGE. Two extra rows (corners of a box, dropped after) set the considered box:
    ``extent`` (2, 2) [min, max] corners reproduces a stored frame of a walk with that extent
    exactly; the default, the pose +- FADE_MARGIN_M, includes every landmark that contributes.
    """
    xz = np.asarray(xz, dtype=np.float64)
    box = xz + np.array([[-FADE_MARGIN_M, -FADE_MARGIN_M], [FADE_MARGIN_M, FADE_MARGIN_M]]) \
        if extent is None else np.asarray(extent, dtype=np.float64)
    rows = np.concatenate([xz[None], box])
    scene = enc.visual.scene(city, rows, np.full(3, float(psi)), np.full(3, float(clock)))[:1]
    f = enc.visual.project(scene)
    if rng is not None:
        f = add_noise(f, rng, noise)
    return f[0]
