"""Top views of episodes (OpenCV): the city's blocks, landmarks, the planned route, the goal
landmark, pedestrians and the agent's path. ``write_video``: an animation of several episodes;
``write_maps``: one PNG a episode, the whole walk at once (where it started, where it ended, a
cross where it collided) with its outcome."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from urbannav_jax import atomic
from urbannav_jax.mp4 import Mp4Writer
from urbannav_jax.sim.episodes import Episode
from urbannav_jax.sim.rollout import EpisodeResult

_PAD_M = 25.0  # metres around the route and the path
_PX_PER_M = 4.0


def _base(c, ep: Episode, res: EpisodeResult):
    """The static map (blocks, landmarks, route, goal) and its metres -> pixels function."""
    pts = np.concatenate([ep.route, res.path, ep.goal_xz[None]])
    lo, hi = pts.min(0) - _PAD_M, pts.max(0) + _PAD_M
    w, h = (int(v) for v in np.ceil((hi - lo) * _PX_PER_M))

    def px(xz):
        p = (np.asarray(xz) - lo) * _PX_PER_M
        return np.stack([p[..., 0], h - p[..., 1]], axis=-1).round().astype(np.int32)

    base = np.full((h, w, 3), 70, np.uint8)  # streets: dark grey
    for i in range(c.blocks):
        for j in range(c.blocks):
            a = px([c.xs[i] + c.road_half, c.zs[j] + c.road_half])
            b = px([c.xs[i + 1] - c.road_half, c.zs[j + 1] - c.road_half])
            cv2.rectangle(base, tuple(map(int, a)), tuple(map(int, b)), (170, 170, 170), -1)  # sidewalk
            a = px([c.xs[i] + c.facade_inset, c.zs[j] + c.facade_inset])
            b = px([c.xs[i + 1] - c.facade_inset, c.zs[j + 1] - c.facade_inset])
            cv2.rectangle(base, tuple(map(int, a)), tuple(map(int, b)), (110, 90, 80), -1)  # building
    for p in px(c.landmarks.xz):
        cv2.circle(base, tuple(map(int, p)), 2, (60, 160, 230), -1)
    cv2.polylines(base, [px(ep.route)], False, (80, 200, 80), 2)
    g = px(ep.goal_xz)
    cv2.circle(base, tuple(map(int, g)), 6, (30, 30, 220), 2)
    return base, px


def _frames(c, ep: Episode, res: EpisodeResult, substeps: int) -> list[np.ndarray]:
    base, px = _base(c, ep, res)
    frames = []
    step = max(substeps // 2, 1)  # two frames per simulated second
    for k in range(0, len(res.path), step):
        img = base.copy()
        cv2.polylines(img, [px(res.path[: k + 1])], False, (220, 60, 60), 2)
        clock = ep.clock + k / substeps
        for q in px(c.pedestrians.positions(np.array([clock]))[0]):
            cv2.circle(img, tuple(map(int, q)), 2, (250, 250, 250), -1)
        cv2.circle(img, tuple(map(int, px(res.path[k]))), 4, (220, 60, 60), -1)
        cv2.putText(img, f"{res.method} {ep.episode_id} t={k / substeps:.0f}s", (5, 14),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1)
        frames.append(img)
    last = frames[-1].copy()
    cv2.putText(last, res.outcome, (5, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 0), 1)
    return frames + [last] * 4


def write_video(path: str | Path, items: list[tuple[object, Episode, EpisodeResult]], substeps: int,
                fps: int = 4) -> Path:
    """An MP4 (H.264, or mp4v without PyAV: ``urbannav_jax/mp4.py``) of the episodes one after
    another; frames are letterboxed to one size."""
    clips = [_frames(c, ep, res, substeps) for c, ep, res in items]
    h = max(f.shape[0] for clip in clips for f in clip)
    w = max(f.shape[1] for clip in clips for f in clip)
    h, w = h + h % 2, w + w % 2
    path = Path(path)
    with atomic.replacing(path) as tmp:
        tmp = Path(tmp)
        out = tmp.with_suffix(".mp4") if tmp.suffix != ".mp4" else tmp
        writer = Mp4Writer(out, fps)
        for clip in clips:
            for f in clip:
                canvas = np.zeros((h, w, 3), np.uint8)
                canvas[: f.shape[0], : f.shape[1]] = f
                writer.add(canvas)
        writer.close()
        if out != tmp:
            out.replace(tmp)
    return path


def episode_map(c, ep: Episode, res: EpisodeResult) -> np.ndarray:
    """One picture of an episode: the whole path (start: a square, end: a dot, or a cross where it
    collided), the goal circled, the outcome and path length written at the top."""
    img, px = _base(c, ep, res)
    path = px(res.path)
    cv2.polylines(img, [path], False, (220, 60, 60), 2)
    x0, y0 = (int(v) for v in path[0])
    cv2.rectangle(img, (x0 - 4, y0 - 4), (x0 + 4, y0 + 4), (255, 255, 255), 2)
    x1, y1 = (int(v) for v in path[-1])
    if res.collision:
        cv2.line(img, (x1 - 7, y1 - 7), (x1 + 7, y1 + 7), (0, 255, 255), 3)
        cv2.line(img, (x1 - 7, y1 + 7), (x1 + 7, y1 - 7), (0, 255, 255), 3)
    else:
        cv2.circle(img, (x1, y1), 5, (220, 60, 60), -1)
    cv2.putText(img, f"{res.method} {ep.episode_id}", (5, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1)
    cv2.putText(img, f"{res.outcome}, {res.path_m:.0f} m walked ({res.shortest_m:.0f} m shortest)", (5, 30),
                cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 0), 1)
    return img


def write_maps(folder: str | Path, items: list[tuple[object, Episode, EpisodeResult]]) -> list[Path]:
    """``<folder>/<episode>.png`` for each (city, episode, result); each file written atomically."""
    folder = Path(folder)
    paths = []
    for c, ep, res in items:
        ok, png = cv2.imencode(".png", episode_map(c, ep, res))
        if not ok:
            raise RuntimeError(f"OpenCV could not encode the map of {ep.episode_id} as PNG")
        paths.append(atomic.write_bytes(folder / f"{ep.episode_id}.png", png.tobytes()))
    return paths
