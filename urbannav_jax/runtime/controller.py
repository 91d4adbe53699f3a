"""Waypoint -> velocity command, and the motion the commands imply (NumPy and the standard library).

The field's deployment convention (docs/REFERENCE.md, "Deployment"): one predicted waypoint, index
2 by default, is the local target; with dt = 1 / frame_rate the command is ``v = dx / dt`` and
``w = atan2(dy, dx) / dt``, then ``v`` is clipped to ``[0, max_v]`` (the robot never reverses) and
``w`` to ``[-max_w, max_w]``.

Two frames meet here, so every function names which one it takes:

- the policy's egocentric camera frame (docs/REFERENCE.md, "Task"; ``data/geometry.py``): the
  ground plane is the camera's x-z plane with OpenCV axes, so a 2-D point is ``[x, z]`` with
  **x = metres to the right** and **z = metres forward**;
- the robot's base frame (ROS REP 103): **x forward, y to the left**, yaw and angular velocity
  positive counter-clockwise (a left turn).

So a waypoint ``[x, z]`` is the robot target ``(dx, dy) = (z, -x)``: a waypoint to the right
(x > 0) gives a negative angular velocity, a right turn.

``atan2`` rather than the reference code's ``arctan(dy / dx)``: they agree whenever the target is
ahead (dx > 0) and give the same pure turn of ``sign(dy) * pi / 2 / dt`` for a target exactly
beside the robot; for a target behind (dx < 0) ``arctan`` turns away from it, ``atan2`` towards it.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np


class Command(NamedTuple):
    """A velocity command in the robot's base frame (geometry_msgs/Twist ``linear.x``, ``angular.z``)."""

    linear: float  # m/s forward
    angular: float  # rad/s, positive = counter-clockwise (left)


STOP = Command(0.0, 0.0)


class Pose2D(NamedTuple):
    """A planar pose in a fixed odometry frame, REP 103: x forward and y left at yaw 0, yaw CCW (rad)."""

    x: float
    y: float
    yaw: float


ORIGIN = Pose2D(0.0, 0.0, 0.0)


def camera_to_robot(xz: np.ndarray) -> np.ndarray:
    """(..., 2) egocentric ``[x right, z forward]`` -> (..., 2) robot ``[forward, left]``."""
    xz = np.asarray(xz, dtype=np.float64)
    return np.stack([xz[..., 1], -xz[..., 0]], axis=-1)


def robot_to_camera(fl: np.ndarray) -> np.ndarray:
    """(..., 2) robot ``[forward, left]`` -> (..., 2) egocentric ``[x right, z forward]``."""
    fl = np.asarray(fl, dtype=np.float64)
    return np.stack([-fl[..., 1], fl[..., 0]], axis=-1)


def local_target(waypoints_Px2: np.ndarray, index: int, step_length_m: float) -> np.ndarray:
    """The waypoint the controller follows, in metres, egocentric ``[x, z]``: ``waypoints[index]``
    (step units) times the robot's metres per step."""
    w = np.asarray(waypoints_Px2, dtype=np.float64)
    if w.ndim != 2 or w.shape[-1] != 2:
        raise ValueError(f"waypoints: expected shape (P, 2), got {w.shape}")
    if not 0 <= index < w.shape[0]:
        raise ValueError(f"waypoint index {index} is outside the {w.shape[0]} predicted waypoints")
    return w[index] * float(step_length_m)


def wrap_angle(theta: float) -> float:
    """theta in (-pi, pi]."""
    return math.pi - (math.pi - theta) % (2.0 * math.pi)


def velocity_command(target_xz_m: np.ndarray, *, dt_s: float, max_v: float, max_w: float,
                     heading_rad: float | None = None, eps: float = 1e-8) -> Command:
    """The command that reaches the egocentric target ``[x, z]`` (metres) in ``dt_s``, clipped.

    ``heading_rad`` (robot frame, CCW from forward) is used only when the target is the robot's
    own position, where no direction is defined: the robot then turns in place towards it.
    """
    dx, dy = (float(c) for c in camera_to_robot(target_xz_m))
    if not (math.isfinite(dx) and math.isfinite(dy)):
        return STOP  # a NaN prediction must never become a motion
    if abs(dx) < eps and abs(dy) < eps:
        v, w = 0.0, (wrap_angle(heading_rad) / dt_s if heading_rad is not None and math.isfinite(heading_rad)
                     else 0.0)
    else:
        v, w = dx / dt_s, math.atan2(dy, dx) / dt_s
    return Command(float(np.clip(v, 0.0, max_v)), float(np.clip(w, -max_w, max_w)))


def integrate(pose: Pose2D, command: Command, dt_s: float) -> Pose2D:
    """Dead reckoning: the pose after driving ``command`` for ``dt_s`` (exact unicycle arc)."""
    v, w = command
    dtheta = w * dt_s
    if abs(dtheta) < 1e-9:
        fwd, left = v * dt_s, 0.0
    else:
        fwd, left = v / w * math.sin(dtheta), v / w * (1.0 - math.cos(dtheta))
    c, s = math.cos(pose.yaw), math.sin(pose.yaw)
    return Pose2D(pose.x + c * fwd - s * left, pose.y + s * fwd + c * left, wrap_angle(pose.yaw + dtheta))


def relative_xz(poses: list[Pose2D] | tuple[Pose2D, ...], current: Pose2D) -> np.ndarray:
    """(N, 2) egocentric ``[x right, z forward]`` metres of each pose's position in ``current``'s frame."""
    p = np.asarray([(q.x, q.y) for q in poses], dtype=np.float64).reshape(-1, 2)
    d = p - np.array([current.x, current.y])
    c, s = math.cos(current.yaw), math.sin(current.yaw)
    fl = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=-1)  # R(-yaw) d
    return robot_to_camera(fl)
