"""The authors' sampler (CASIA-IVA-Lab/UrbanNav utils/urbannav_dataset.py; docs/REFERENCE.md, "Sampler").

Split in two so an evaluation set can be drawn once and stored:
  * ``draw_specs`` / ``draw_spec`` hold all the sampler's randomness except the input noise:
    which instruction of the goal, whether the sample is an arrival, and the start frame;
  * ``build_samples`` turns specs (plus their drawn input noise) into arrays, deterministically,
    a whole batch at once; ``build_sample`` is one of them.

Indices are 1 Hz frames/poses: frame i of a trajectory and 1 Hz pose i are the same instant.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from urbannav_jax.config import SamplerConfig
from urbannav_jax.data.geometry import planar_relative, quat_to_matrix
from urbannav_jax.data.store import FeatureStore


class SampleSpec(NamedTuple):
    """Everything random about one sample but the input noise."""

    traj: int  # trajectory index in the store
    goal_index: int  # row of the store's goal table
    target_row: int  # row of the target table: the chosen instruction
    start: int  # first frame s; frames s .. s+context+pred-1 are used
    arrived: bool


class SampleSpecs(NamedTuple):
    """A struct of arrays of SampleSpec fields, (N,) each."""

    traj: np.ndarray  # int64
    goal_index: np.ndarray  # int64
    target_row: np.ndarray  # int64
    start: np.ndarray  # int64
    arrived: np.ndarray  # bool

    def __len__(self) -> int:
        return int(self.traj.shape[0])

    def __getitem__(self, i: int) -> SampleSpec:
        return SampleSpec(int(self.traj[i]), int(self.goal_index[i]), int(self.target_row[i]),
                          int(self.start[i]), bool(self.arrived[i]))


def check_compatible(store: FeatureStore, cfg: SamplerConfig) -> None:
    """The store's 1 Hz table was cut with its own pose_stride; the sampler must agree."""
    if store.pose_stride != cfg.pose_stride:
        raise ValueError(f"{store.path}: store pose_stride {store.pose_stride} != sampler.pose_stride "
                         f"{cfg.pose_stride}; rebuild the store or change the config")


def usable_trajectories(store: FeatureStore, cfg: SamplerConfig) -> np.ndarray:
    """(N_traj,) bool: ``traj_len - context - max(search_lower, pred) >= 0`` (the authors' filter)."""
    check_compatible(store, cfg)
    n = np.asarray(store.traj_len)
    return n - cfg.context - max(cfg.search_lower, cfg.pred) >= 0


def usable_goals(store: FeatureStore, cfg: SamplerConfig,
                 trajectories: np.ndarray | None = None) -> np.ndarray:
    """(N,) int64 goal-table rows the sampler draws from, in store order.

    The authors keep a label key ``t_g`` of a usable trajectory when
    ``context + search_lower < t_g < traj_len``. Two more conditions guarantee that every start
    the sampler can draw has all its poses; both hold whenever ``search_lower >= pred`` (the
    authors' 10 >= 8), so they change nothing there: the latest window ends inside the
    trajectory (``t_g - search_lower + pred <= traj_len``) and an arrival start is not negative
    (``t_g >= context + pred``).

    ``trajectories``: optional trajectory indices (e.g. the training part of a train/val split);
    only goals of those trajectories are kept.
    """
    traj = np.asarray(store.goal_traj, dtype=np.int64)
    t_g = np.asarray(store.goal_t, dtype=np.int64)
    n = np.asarray(store.traj_len)[traj]
    keep = usable_trajectories(store, cfg)[traj]
    keep &= (cfg.context + cfg.search_lower < t_g) & (t_g < n)
    keep &= (t_g - cfg.search_lower + cfg.pred <= n) & (t_g >= cfg.context + cfg.pred)
    if trajectories is not None:
        chosen = np.zeros(store.num_trajectories, dtype=bool)
        chosen[np.asarray(trajectories, dtype=np.int64)] = True
        keep &= chosen[traj]
    return np.flatnonzero(keep).astype(np.int64)


def draw_specs(store: FeatureStore, goal_indices: np.ndarray, rng: np.random.Generator,
               cfg: SamplerConfig) -> SampleSpecs:
    """Draw one sample spec per goal row, vectorised (docs/REFERENCE.md, "Sampler", per-sample steps 1-3).

    1. one of the goal's instructions, uniformly;
    2. ``arrived = distance < arrived_threshold and U < arrived_prob``;
    3. start ``s = t_g - context - pred`` if arrived, else
       ``randint(max(t_g - search_upper, context), t_g - search_lower) - context`` (inclusive).
    """
    g = np.asarray(goal_indices, dtype=np.int64).reshape(-1)
    n = g.shape[0]
    traj = np.asarray(store.goal_traj[g], dtype=np.int64)
    t_g = np.asarray(store.goal_t[g], dtype=np.int64)
    first = np.asarray(store.goal_target_offset[g], dtype=np.int64)
    count = np.asarray(store.goal_target_count[g], dtype=np.int64)

    target = first + rng.integers(0, count, size=n)
    near = np.asarray(store.target_distance[target]) < cfg.arrived_threshold
    arrived = near & (rng.random(n) < cfg.arrived_prob)
    lo = np.maximum(t_g - cfg.search_upper, cfg.context)
    hi = t_g - cfg.search_lower
    if (lo > hi).any():
        bad = int(g[np.argmax(lo > hi)])
        raise ValueError(f"{store.path}: goal {bad} has no start window; pass goals from usable_goals()")
    drawn = rng.integers(lo, hi, endpoint=True, size=n)
    start = np.where(arrived, t_g - cfg.context - cfg.pred, drawn - cfg.context)
    return SampleSpecs(traj, g, target, start.astype(np.int64), arrived)


def draw_spec(store: FeatureStore, goal_index: int, rng: np.random.Generator,
              cfg: SamplerConfig) -> SampleSpec:
    """``draw_specs`` for one goal row, with the same draws in the same order (so the same
    result for the same RNG state); scalar code because it runs once per training sample."""
    g = int(goal_index)
    traj, t_g = int(store.goal_traj[g]), int(store.goal_t[g])
    target = int(store.goal_target_offset[g]) + int(rng.integers(0, int(store.goal_target_count[g])))
    near = bool(store.target_distance[target] < cfg.arrived_threshold)
    arrived = bool(rng.random() < cfg.arrived_prob) and near
    lo, hi = max(t_g - cfg.search_upper, cfg.context), t_g - cfg.search_lower
    if lo > hi:
        raise ValueError(f"{store.path}: goal {g} has no start window; pass goals from usable_goals()")
    drawn = int(rng.integers(lo, hi, endpoint=True))
    start = t_g - cfg.context - cfg.pred if arrived else drawn - cfg.context
    return SampleSpec(traj, g, target, start, arrived)


def build_samples(store: FeatureStore, specs: SampleSpecs, noise: np.ndarray | None,
                  cfg: SamplerConfig) -> dict[str, np.ndarray]:
    """Arrays of N samples at once (docs/REFERENCE.md, "Sampler", per-sample steps 4-6); the keys
    are ``batch.SAMPLE_FIELDS``, each with a leading (N,) axis.

    obs (N, T, D_v) / future (N, H, D_v) float16 features of frames s..s+T-1 / s+T..s+T+H-1;
    text (N, D_t) float16; past (N, T, 2), waypoints (N, H, 2) float32 [x, z] in the frame of the
    current pose ``pose[s+T-1]``, divided by ``max(step_scale, min_step_scale)``; ``noise``
    (N, T, 2), the input noise already drawn, is added to past after the division; goal (N, 2)
    float32 the position of ``pose[t_g]`` in the current frame, in metres; arrived, step_scale
    (N,) float32.

    One gather per array for the whole batch: per sample, the Python around a handful of small
    reads cost 55 us, about 3.5 ms of a 64-sample batch against a 16 ms train step.
    """
    t, h = cfg.context, cfg.pred
    traj, s = np.asarray(specs.traj, np.int64), np.asarray(specs.start, np.int64)
    t_g = np.asarray(store.goal_t, np.int64)[specs.goal_index]
    n_1hz = np.asarray(store.traj_len, np.int64)[traj]
    bad = (s < 0) | (s + t + h > n_1hz) | (t_g >= n_1hz)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"{store.path}: {specs[i]} needs 1 Hz poses up to {max(s[i] + t + h, t_g[i] + 1)} "
                         f"but trajectory {traj[i]} has {n_1hz[i]}")

    window = s[:, None] + np.arange(t + h)  # (N, T+H) 1 Hz frames = pose rows of the window
    pose_rows = (np.asarray(store.traj_pose_offset, np.int64)[traj][:, None]
                 + store.pose_stride * np.concatenate([window, t_g[:, None]], axis=1))
    rows = store.poses[pose_rows]  # (N, T+H+1, 7): the window, then the goal pose
    rel = planar_relative(rows, rows[:, t - 1])  # (N, T+H+1, 2) metres, current frame
    scale = np.maximum(np.asarray(store.traj_step_scale, np.float64)[traj], cfg.min_step_scale)
    past = rel[:, :t] / scale[:, None, None]
    if noise is not None:
        past = past + noise
    feats = store.visual[store.frame_rows(traj, window)]  # (N, T+H, D_v)
    return {
        "obs": feats[:, :t],
        "future": feats[:, t:],
        "text": store.text_features(np.asarray(store.target_instr)[specs.target_row]),
        "past": past.astype(np.float32),
        "waypoints": (rel[:, t: t + h] / scale[:, None, None]).astype(np.float32),
        "arrived": np.asarray(specs.arrived, np.float32),
        "goal": rel[:, -1].astype(np.float32),
        "step_scale": scale.astype(np.float32),
    }


def input_noise(rng: np.random.Generator | None, cfg: SamplerConfig) -> np.ndarray | None:
    """(T, 2) the input noise of one sample's past, drawn from ``rng`` (None without an RNG or
    with ``input_noise = 0``): the sampler's last draw for a sample, after its spec."""
    if rng is None or cfg.input_noise <= 0:
        return None
    return rng.normal(0.0, cfg.input_noise, size=(cfg.context, 2))


def specs_of(specs: list[SampleSpec]) -> SampleSpecs:
    """A list of SampleSpec as a SampleSpecs struct of arrays."""
    cols = list(zip(*specs)) if specs else [()] * len(SampleSpec._fields)
    return SampleSpecs(*(np.asarray(c, np.int64) for c in cols[:4]), np.asarray(cols[4], bool))


def build_sample(store: FeatureStore, spec: SampleSpec, noise_rng: np.random.Generator | None,
                 cfg: SamplerConfig) -> dict[str, np.ndarray]:
    """``build_samples`` of one spec, without the leading axis; the input noise is drawn from
    ``noise_rng`` (``input_noise``), so spec and noise come from one RNG stream per sample."""
    noise = input_noise(noise_rng, cfg)
    out = build_samples(store, specs_of([spec]), None if noise is None else noise[None], cfg)
    return {k: v[0] for k, v in out.items()}


# Where a frame shows the goal: what the goal head's loss (``model.goal_head``) and the decision
# windows both take as "in view".
GOAL_VIEW_DEG = 60.0  # the goal lies within this bearing of the current view axis (a 120 degree camera)
GOAL_VIEW_M = 60.0  # ... and this close (farther landmarks are not resolved)
