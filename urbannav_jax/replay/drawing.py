"""One replay step as a picture (OpenCV): the frame, a bird's-eye view of the plan, the numbers.

    +-------------------------+------------------+
    | camera frame            | bird's-eye view  |  forward is up, right is right (the policy's
    | (letterboxed)           | (step units)     |  egocentric [x, z]); robot at the bottom centre
    +-------------------------+------------------+
    | step, time, arrival probability bar, command, instruction, STOPPED |
    +--------------------------------------------+

In the bird's-eye view: predicted waypoints orange (the local target ringed red), the true path
green (stored trajectories only), the past poses fed to the policy grey, and the path the
command would drive for one waypoint horizon cyan.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

from urbannav_jax.runtime.controller import ORIGIN, Command, integrate, relative_xz
from urbannav_jax.runtime.navigator import NavStep

FRAME_W, PANEL_H, BEV_W, INFO_H = 480, 360, 360, 120
BG, GRID, AXIS, TEXT = (32, 32, 32), (64, 64, 64), (110, 110, 110), (235, 235, 235)
PRED, TARGET, TRUE, PAST, DRIVE, STOP_RED = (0, 150, 255), (40, 40, 230), (80, 200, 80), (170, 170, 170), \
    (230, 210, 60), (60, 60, 235)
FONT = cv2.FONT_HERSHEY_SIMPLEX


class StepView(NamedTuple):
    """What the picture of one step shows besides the navigator's decision."""

    index: int
    time_s: float
    frame_rgb: np.ndarray | None  # (H, W, 3) uint8, or None when the replay has features only
    instruction: str
    truth: np.ndarray | None  # (P, 2) true future positions, step units, or None
    arrival_threshold: float
    arrival_steps: int
    metres_per_step: float
    dt_s: float
    waypoint_index: int


def _letterbox(rgb: np.ndarray | None, w: int, h: int) -> np.ndarray:
    out = np.zeros((h, w, 3), np.uint8)
    if rgb is None:
        cv2.putText(out, "no frame (features only)", (20, h // 2), FONT, 0.6, TEXT, 1, cv2.LINE_AA)
        return out
    s = min(w / rgb.shape[1], h / rgb.shape[0])
    nw, nh = max(1, round(rgb.shape[1] * s)), max(1, round(rgb.shape[0] * s))
    img = cv2.resize(rgb[..., ::-1], (nw, nh), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    y, x = (h - nh) // 2, (w - nw) // 2
    out[y: y + nh, x: x + nw] = img
    return out


def _drive_path(command: Command, dt_s: float, n: int, metres_per_step: float) -> np.ndarray:
    """(n + 1, 2) egocentric [x, z] step units of driving ``command`` for n periods from the robot."""
    poses = [ORIGIN]
    for _ in range(n):
        poses.append(integrate(poses[-1], command, dt_s))
    return relative_xz(poses, ORIGIN) / metres_per_step


def _bird_eye(step: NavStep, view: StepView) -> np.ndarray:
    img = np.full((PANEL_H, BEV_W, 3), BG, np.uint8)
    clouds = [step.waypoints] + [a for a in (view.truth, step.past_poses) if a is not None]
    finite = np.concatenate([c[np.isfinite(c).all(axis=1)] for c in clouds] + [np.zeros((1, 2))])
    # the robot sits low in the panel: most of the view is ahead, the past poses fit behind it
    ox, oy = BEV_W // 2, int(PANEL_H * 0.75)
    ahead = max(float(finite[:, 1].max()), 3.0)
    behind = max(float(-finite[:, 1].min()), 1.0)
    side = max(float(np.abs(finite[:, 0]).max()), 1.0)
    scale = min((oy - 30) / ahead, (PANEL_H - oy - 12) / behind, (BEV_W / 2 - 12) / side) / 1.05
    scale = max(scale, 1.0)  # a wild prediction (hundreds of steps) runs off the panel instead of vanishing
    reach = max(ox, oy, PANEL_H - oy) / scale

    def px(xz: np.ndarray) -> np.ndarray:
        xz = np.nan_to_num(np.asarray(xz, np.float64).reshape(-1, 2), nan=0.0)
        return np.stack([ox + xz[:, 0] * scale, oy - xz[:, 1] * scale], axis=1).round().astype(np.int32)

    spacing = 1 if reach <= 12 else 5 if reach <= 40 else 10
    for k in range(-int(reach) - 1, int(reach) + 2):
        if k % spacing:
            continue
        colour = AXIS if k == 0 else GRID
        cv2.line(img, (int(ox + k * scale), 0), (int(ox + k * scale), PANEL_H), colour, 1)
        cv2.line(img, (0, int(oy - k * scale)), (BEV_W, int(oy - k * scale)), colour, 1)

    def polyline(xz: np.ndarray, colour, dots: bool) -> None:
        pts = px(np.vstack([np.zeros((1, 2)), xz]))
        cv2.polylines(img, [pts], False, colour, 2, cv2.LINE_AA)
        if dots:
            for p in pts[1:]:
                cv2.circle(img, tuple(map(int, p)), 3, colour, -1, cv2.LINE_AA)

    if step.past_poses is not None:
        for p in px(step.past_poses):
            cv2.circle(img, tuple(map(int, p)), 3, PAST, -1, cv2.LINE_AA)
    if view.truth is not None:
        polyline(view.truth[np.isfinite(view.truth).all(axis=1)], TRUE, True)
    polyline(_drive_path(step.command, view.dt_s, 8, view.metres_per_step), DRIVE, False)
    polyline(step.waypoints, PRED, True)
    target = px(step.waypoints[view.waypoint_index])[0]
    cv2.circle(img, tuple(map(int, target)), 7, TARGET, 2, cv2.LINE_AA)
    robot = np.array([[ox, oy - 9], [ox - 6, oy + 6], [ox + 6, oy + 6]], np.int32)
    cv2.fillPoly(img, [robot], TEXT)
    grid = f"grid: {spacing} step{'s' if spacing > 1 else ''} = {spacing * view.metres_per_step:.2f} m"
    cv2.putText(img, grid, (8, 18), FONT, 0.45, TEXT, 1, cv2.LINE_AA)
    legend = [("predicted", PRED), ("target", TARGET), ("command", DRIVE)]
    legend += [("true", TRUE)] if view.truth is not None else []
    legend += [("past", PAST)] if step.past_poses is not None else []
    for i, (name, colour) in enumerate(legend):
        cv2.putText(img, name, (BEV_W - 90, 18 + 16 * i), FONT, 0.42, colour, 1, cv2.LINE_AA)
    return img


def _info(step: NavStep, view: StepView, width: int) -> np.ndarray:
    img = np.full((INFO_H, width, 3), BG, np.uint8)
    put = lambda text, y, colour=TEXT, s=0.5: cv2.putText(img, text, (10, y), FONT, s, colour, 1, cv2.LINE_AA)
    put(f"step {view.index}   t = {view.time_s:.2f} s", 20)
    # arrival probability bar with the threshold marked
    x0, x1, y0 = 10, 310, 32
    cv2.rectangle(img, (x0, y0), (x1, y0 + 14), GRID, -1)
    p = float(np.clip(step.arrival_prob, 0, 1)) if np.isfinite(step.arrival_prob) else 0.0
    cv2.rectangle(img, (x0, y0), (int(x0 + p * (x1 - x0)), y0 + 14), STOP_RED if step.stopped else PRED, -1)
    xt = int(x0 + view.arrival_threshold * (x1 - x0))
    cv2.line(img, (xt, y0 - 3), (xt, y0 + 17), TEXT, 1)
    cv2.putText(img, f"arrival p = {step.arrival_prob:.3f}  (above {view.arrival_threshold:.2f}: "
                     f"{step.arrived_streak}/{view.arrival_steps})", (x1 + 10, y0 + 12), FONT, 0.45, TEXT, 1,
                cv2.LINE_AA)
    v, w = step.command
    put(f"command  v = {v:+.3f} m/s   w = {w:+.3f} rad/s   (target x = {step.target_m[0]:+.3f} m, "
        f"z = {step.target_m[1]:+.3f} m)", 68)
    text = view.instruction if len(view.instruction) <= 100 else view.instruction[:97] + "..."
    put(f'"{text}"', 90, s=0.45)
    if step.stopped:
        put("STOPPED: goal reached", 112, STOP_RED, 0.55)
    return img


def draw_step(step: NavStep, view: StepView) -> np.ndarray:
    """(H, W, 3) uint8 BGR picture of one step (OpenCV's channel order, ready for imwrite)."""
    top = np.concatenate([_letterbox(view.frame_rgb, FRAME_W, PANEL_H), _bird_eye(step, view)], axis=1)
    return np.concatenate([top, _info(step, view, top.shape[1])], axis=0)
