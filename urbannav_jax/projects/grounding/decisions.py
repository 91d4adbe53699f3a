"""Decision windows: the training windows where the instruction settles which way to go, and
the stream extension that draws more of them (``train.decision_share``; docs/research/grounding.md).

Uniform starts rarely land on a window whose context walks straight on while the horizon turns
at an intersection with the goal in view (4% of the embedded benchmark's), so a policy can learn
to ignore the instruction at the turns it matters for. ``DecisionWindows`` (a ``StartRule``) gives
a non-arrival sample of a goal with such windows its start among them with probability ``share``.
"""

from __future__ import annotations

import numpy as np

from urbannav_jax.config import Config, SamplerConfig
from urbannav_jax.data.extensions import StartRule
from urbannav_jax.data.geometry import quat_to_matrix
from urbannav_jax.data.sampling import GOAL_VIEW_DEG, GOAL_VIEW_M, SampleSpec, usable_goals
from urbannav_jax.data.store import FeatureStore

PAST_STRAIGHT_DEG = 15.0  # the context walks straight on: heading changes at most this much over it
FUTURE_TURN_DEG = 45.0  # ... and the horizon turns at least this much: a decision at an intersection


def headings(poses_Nx7: np.ndarray) -> np.ndarray:
    """(N,) unwrapped ground-plane heading of each camera's optical axis, radians: the z axis of
    the pose's rotation projected on the x-z plane (the plane the waypoints live in)."""
    forward = quat_to_matrix(np.asarray(poses_Nx7, dtype=np.float64)[:, 3:7])[:, :, 2]
    return np.unwrap(np.arctan2(forward[:, 0], forward[:, 2]))


def decision_starts(store: FeatureStore, goal_indices: np.ndarray, cfg: SamplerConfig) -> dict[int, np.ndarray]:
    """For each goal row: the non-arrival starts the sampler may draw (``draw_spec``'s range) whose
    window is a decision the instruction settles. The context is straight (heading change
    <= PAST_STRAIGHT_DEG), the horizon turns (>= FUTURE_TURN_DEG between the current and the last
    future pose), and the goal's position lies in the view (bearing <= GOAL_VIEW_DEG, distance <=
    GOAL_VIEW_M; occlusion is not known from poses) of at least one context frame: close to the
    corner the goal has usually left a 120 degree view, and only the earlier frames show it. Uniform starts
    rarely land on such windows (4% of the embedded benchmark's), so a policy can learn to ignore
    the instruction at the turns it matters for; ``train.decision_share`` draws from them more often
    (``DecisionWindows``; docs/research/grounding.md).
    Goals without such a window are absent from the result.
    """
    t, h = cfg.context, cfg.pred
    out: dict[int, np.ndarray] = {}
    loaded = -1  # goals come grouped by trajectory: each trajectory's poses are read once
    for g in np.asarray(goal_indices, dtype=np.int64).reshape(-1):
        traj, t_g = int(store.goal_traj[g]), int(store.goal_t[g])
        if traj != loaded:
            poses, loaded = store.poses_1hz(traj), traj
            yaw = headings(poses)
        lo, hi = max(t_g - cfg.search_upper, t), t_g - cfg.search_lower
        if lo > hi:
            continue
        start = np.arange(lo, hi + 1, dtype=np.int64) - t
        cur = start + t - 1
        past = np.abs(np.rad2deg(yaw[cur] - yaw[start]))
        turn = np.abs(np.rad2deg(yaw[cur + h] - yaw[cur]))
        frames = start[:, None] + np.arange(t)  # (n, t) every context frame of each window
        rot = quat_to_matrix(poses[frames, 3:7])  # (n, t, 3, 3) camera-to-world
        rel = np.einsum("ntji,ntj->nti", rot, poses[t_g, :3] - poses[frames, :3])[..., [0, 2]]  # goal, camera [x, z]
        bearing = np.rad2deg(np.abs(np.arctan2(rel[..., 0], rel[..., 1])))
        in_view = (rel[..., 1] > 0.5) & (bearing <= GOAL_VIEW_DEG) & (np.hypot(rel[..., 0], rel[..., 1]) <= GOAL_VIEW_M)
        keep = (past <= PAST_STRAIGHT_DEG) & (turn >= FUTURE_TURN_DEG) & in_view.any(1)
        if keep.any():
            out[int(g)] = start[keep]
    return out


class DecisionWindows(StartRule):
    """A non-arrival sample of a goal with decision windows starts in one of them, uniformly, with
    probability ``share``: one uniform draw from the sample's generator, and a second to pick the
    window when it does (none at share 0, which is the authors' sampler)."""

    def __init__(self, starts: dict[int, np.ndarray], share: float):
        self.starts, self.share = starts, float(share)

    def __call__(self, spec: SampleSpec, rng: np.random.Generator) -> SampleSpec:
        options = self.starts.get(spec.goal_index) if self.share > 0 else None
        if options is not None and not spec.arrived and rng.random() < self.share:
            spec = spec._replace(start=int(options[rng.integers(0, len(options))]))
        return spec


def start_rule(cfg: Config, store: FeatureStore) -> DecisionWindows | None:
    """The stream extension of ``train.decision_share`` (None at 0, the authors' sampler)."""
    if cfg.train.decision_share <= 0:
        return None
    return DecisionWindows(decision_starts(store, usable_goals(store, cfg.sampler), cfg.sampler),
                           cfg.train.decision_share)
