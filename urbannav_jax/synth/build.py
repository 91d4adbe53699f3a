"""Generate the embedded benchmark's three splits and write them as feature stores.

Splits: ``train`` (walks in the training cities), ``test_seen`` (new walks in the same cities),
``test_unseen`` (new cities from another seed stream). Every random draw comes from a
``np.random.SeedSequence(cfg.seed, spawn_key=(stream, city[, walk]))``, so a city or a walk
depends only on its own key: changing one split's walk count leaves the other splits
byte-identical (``train_cities`` sets the cities of both train and test_seen, by design).
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from urbannav_jax.config import SynthConfig, to_dict
from urbannav_jax.data.store import MANIFEST, FeatureStore, Target
from urbannav_jax.data.store_writer import StoreWriter
from urbannav_jax.synth.city import City, Concepts, generate_city
from urbannav_jax.synth.language import TextEncoder, instructions
from urbannav_jax.synth.render import GoalEvent, SceneProjection, add_noise, goal_events
from urbannav_jax.synth.walks import POSE_HZ, Walk, dpvo_poses, simulate_walk

SPLITS = ("train", "test_seen", "test_unseen")
ENCODERS = {"visual": "synth-scene-projection-v1", "text": "synth-text-projection-v1"}
GENERATOR = "urbannav_jax.synth"
GENERATOR_VERSION = 1
CONCEPT_DIM = 32  # latent width of the shared class/attribute space
_BATCH_WALKS = 32  # walks whose frames are projected in one matrix product

# Seed streams (the first spawn_key entry).
_CONCEPTS, _VISUAL, _TEXT = 0, 1, 2
_SEEN_CITY, _UNSEEN_CITY = 10, 11
_TRAIN_WALK, _SEEN_WALK, _UNSEEN_WALK = 20, 21, 22
# Id numbering: test_seen walks and test_unseen cities get their own ranges, so ids are unique
# across splits without depending on another split's size.
_SEEN_WALK_BASE, _UNSEEN_CITY_BASE = 5000, 1000
_TRAJ_ID_RE = re.compile(r"city(?P<city>\d+)_walk(?P<walk>\d+)")


def _seq(cfg: SynthConfig, *key: int) -> np.random.SeedSequence:
    return np.random.SeedSequence(cfg.seed, spawn_key=key)


def _rng(seq: np.random.SeedSequence) -> np.random.Generator:
    return np.random.default_rng(seq)


def validate(cfg: SynthConfig) -> None:
    """Raise ValueError naming the ``synth.<field>`` that cannot make a benchmark."""
    def need(ok: bool, name: str, what: str) -> None:
        if not ok:
            raise ValueError(f"synth.{name}: expected {what}, got {getattr(cfg, name)!r}")

    need(cfg.seed >= 0, "seed", "an int >= 0")
    need(1 <= cfg.train_cities < _UNSEEN_CITY_BASE, "train_cities", f"1..{_UNSEEN_CITY_BASE - 1}")
    need(1 <= cfg.walks_per_city <= _SEEN_WALK_BASE, "walks_per_city", f"1..{_SEEN_WALK_BASE}")
    need(cfg.test_seen_walks_per_city >= 1, "test_seen_walks_per_city", "an int >= 1")
    need(cfg.test_unseen_cities >= 1, "test_unseen_cities", "an int >= 1")
    need(cfg.test_unseen_walks_per_city >= 1, "test_unseen_walks_per_city", "an int >= 1")
    need(cfg.duration_s >= 30, "duration_s", "seconds >= 30 (the sampler needs 8 + 10 s before a goal)")
    need(cfg.d_v >= 1, "d_v", "an int >= 1")
    need(cfg.d_t >= 1, "d_t", "an int >= 1")
    need(cfg.city_blocks >= 2, "city_blocks", "an int >= 2")
    need(cfg.landmark_spacing >= 4.0, "landmark_spacing", "metres >= 4")
    need(cfg.pedestrians_per_block >= 0, "pedestrians_per_block", "a number >= 0")
    need(cfg.goal_radius > 0, "goal_radius", "metres > 0")
    need(cfg.max_instructions_per_goal >= 1, "max_instructions_per_goal", "an int >= 1")
    need(0 <= cfg.noisy_instruction_share <= 1, "noisy_instruction_share", "a share in [0, 1]")
    for name in ("feature_noise", "text_noise", "vo_drift", "vo_noise"):
        need(getattr(cfg, name) >= 0, name, "a number >= 0")


# ----------------------------------------------------------------------------- generation


@dataclass(frozen=True)
class Encoders:
    """The fixed encoders of both modalities, drawn from the benchmark seed alone."""

    concepts: Concepts
    visual: SceneProjection
    text: TextEncoder

    @staticmethod
    def of(cfg: SynthConfig) -> Encoders:
        concepts = Concepts.draw(_rng(_seq(cfg, _CONCEPTS)), CONCEPT_DIM)
        return Encoders(concepts, SceneProjection.draw(_rng(_seq(cfg, _VISUAL)), concepts, cfg.d_v),
                        TextEncoder.draw(_rng(_seq(cfg, _TEXT)), concepts, cfg.d_t, cfg.text_noise))


@dataclass(frozen=True)
class SynthTrajectory:
    """One generated trajectory with the ground truth behind its store rows."""

    traj_id: str
    city: City
    walk: Walk
    poses: np.ndarray  # (P, 7) DPVO-style rows, P = duration_s * 5
    visual: np.ndarray  # (F, d_v) float32, F = duration_s
    events: list[GoalEvent]  # goals, ordered by t_g
    targets: list[Target]  # 1..max_instructions_per_goal per event, in event order
    target_landmarks: list[int]  # the landmark each target names


@dataclass(frozen=True)
class _SplitPlan:
    city_stream: int
    walk_stream: int
    cities: int
    walks: int
    city_base: int
    walk_base: int


def _plan(split: str, cfg: SynthConfig) -> _SplitPlan:
    if split == "train":
        return _SplitPlan(_SEEN_CITY, _TRAIN_WALK, cfg.train_cities, cfg.walks_per_city, 0, 0)
    if split == "test_seen":
        return _SplitPlan(_SEEN_CITY, _SEEN_WALK, cfg.train_cities, cfg.test_seen_walks_per_city,
                          0, _SEEN_WALK_BASE)
    if split == "test_unseen":
        return _SplitPlan(_UNSEEN_CITY, _UNSEEN_WALK, cfg.test_unseen_cities,
                          cfg.test_unseen_walks_per_city, _UNSEEN_CITY_BASE, 0)
    raise ValueError(f"unknown split {split!r}; the benchmark's splits are {SPLITS}")


def _city(cfg: SynthConfig, p: _SplitPlan, c: int) -> City:
    return generate_city(f"city{p.city_base + c:02d}", _rng(_seq(cfg, p.city_stream, c)),
                         blocks=cfg.city_blocks, landmark_spacing=cfg.landmark_spacing,
                         pedestrians_per_block=cfg.pedestrians_per_block)


def _walk_key(cfg: SynthConfig, p: _SplitPlan, c: int, w: int) -> tuple[np.random.SeedSequence, str]:
    return _seq(cfg, p.walk_stream, c, w), f"city{p.city_base + c:02d}_walk{p.walk_base + w:04d}"


class _Draft(NamedTuple):
    """A trajectory before its frames are projected (projection is batched per city)."""

    traj_id: str
    walk: Walk
    poses: np.ndarray
    scene: np.ndarray  # (F, S)
    feature_rng: np.random.Generator
    events: list[GoalEvent]
    targets: list[Target]
    target_landmarks: list[int]


def _walk_and_poses(cfg: SynthConfig, city: City, plan_s: np.random.SeedSequence,
                    noise_s: np.random.SeedSequence) -> tuple[Walk, np.ndarray]:
    walk = simulate_walk(city, _rng(plan_s), cfg.duration_s)
    return walk, dpvo_poses(walk, _rng(noise_s), vo_noise=cfg.vo_noise, vo_drift=cfg.vo_drift)


def _draft(cfg: SynthConfig, enc: Encoders, city: City, seq: np.random.SeedSequence, traj_id: str) -> _Draft:
    plan_s, noise_s, feat_s, lang_s = seq.spawn(4)  # independent: VO noise never moves the path
    walk, poses = _walk_and_poses(cfg, city, plan_s, noise_s)
    xz_f, yaw_f = walk.frames()
    scene = enc.visual.scene(city, xz_f, yaw_f, walk.clock + np.arange(len(xz_f), dtype=np.float64))
    events = goal_events(city, walk.xz, walk.yaw, POSE_HZ, radius=cfg.goal_radius)
    lang = _rng(lang_s)
    targets, named = [], []
    for ev in events:
        count = int(lang.integers(1, cfg.max_instructions_per_goal + 1))
        for text in instructions(city, ev.landmark, lang, count=count,
                                 noisy_share=cfg.noisy_instruction_share):
            targets.append(Target(ev.t_g, text, ev.distance, ev.bbox))
            named.append(ev.landmark)
    return _Draft(traj_id, walk, poses, scene, _rng(feat_s), events, targets, named)


def _finish(cfg: SynthConfig, enc: Encoders, city: City, drafts: list[_Draft]) -> list[SynthTrajectory]:
    feats = enc.visual.project(np.concatenate([d.scene for d in drafts]))
    ends = np.cumsum([len(d.scene) for d in drafts])
    return [SynthTrajectory(d.traj_id, city, d.walk, d.poses,
                            add_noise(f, d.feature_rng, cfg.feature_noise), d.events, d.targets,
                            d.target_landmarks)
            for d, f in zip(drafts, np.split(feats, ends[:-1]))]


def split_city(split: str, cfg: SynthConfig, city: int) -> City:
    """City number ``city`` of a split (train and test_seen share their cities)."""
    validate(cfg)
    return _city(cfg, _plan(split, cfg), city)


def split_trajectory(split: str, cfg: SynthConfig, city: int, walk: int,
                     enc: Encoders | None = None) -> SynthTrajectory:
    """Walk number ``walk`` in city ``city`` of a split, exactly as ``generate_split`` yields it
    (up to float rounding of the batched projection)."""
    validate(cfg)
    p = _plan(split, cfg)
    enc = enc or Encoders.of(cfg)
    c = _city(cfg, p, city)
    return _finish(cfg, enc, c, [_draft(cfg, enc, c, *_walk_key(cfg, p, city, walk))])[0]


def parse_traj_id(split: str, cfg: SynthConfig, traj_id: str) -> tuple[int, int]:
    """(city, walk) numbers of a split's trajectory id (``split_trajectory`` arguments)."""
    p = _plan(split, cfg)
    m = _TRAJ_ID_RE.fullmatch(traj_id)
    c, w = (int(m["city"]) - p.city_base, int(m["walk"]) - p.walk_base) if m else (-1, -1)
    if not (0 <= c < p.cities and 0 <= w < p.walks):
        raise ValueError(f"{traj_id!r} is not a trajectory of the benchmark's {split} split "
                         f"({p.cities} cities x {p.walks} walks)")
    return c, w


def split_walk(split: str, cfg: SynthConfig, city: int, walk: int,
               city_map: City | None = None) -> tuple[Walk, np.ndarray]:
    """The true walk (map frame) of a split's trajectory and its (P, 7) float32 pose rows as the
    store holds them, without the features or the language (a few milliseconds).
    ``city_map``: that split's city number ``city``, if already generated."""
    p = _plan(split, cfg)
    seq, _ = _walk_key(cfg, p, city, walk)
    plan_s, noise_s, _, _ = seq.spawn(4)  # the same children _draft takes
    walk_, poses = _walk_and_poses(cfg, city_map or _city(cfg, p, city), plan_s, noise_s)
    return walk_, poses.astype(np.float32)


def generate_split(split: str, cfg: SynthConfig, enc: Encoders | None = None) -> Iterator[SynthTrajectory]:
    """The trajectories of one split, in id order (cities outer, walks inner)."""
    validate(cfg)
    enc = enc or Encoders.of(cfg)
    p = _plan(split, cfg)
    for c in range(p.cities):
        city = _city(cfg, p, c)
        for lo in range(0, p.walks, _BATCH_WALKS):
            drafts = [_draft(cfg, enc, city, *_walk_key(cfg, p, c, w))
                      for w in range(lo, min(lo + _BATCH_WALKS, p.walks))]
            yield from _finish(cfg, enc, city, drafts)


# ----------------------------------------------------------------------------- stores


def _source(cfg: SynthConfig, split: str) -> dict:
    return {"generator": GENERATOR, "generator_version": GENERATOR_VERSION, "split": split,
            "synth_config": to_dict(cfg)}


def _write_split(path: Path, split: str, cfg: SynthConfig, enc: Encoders, overwrite: bool) -> Path:
    with StoreWriter(path, d_v=cfg.d_v, d_t=cfg.d_t, pose_stride=POSE_HZ, encoders=ENCODERS,
                     source=_source(cfg, split), overwrite=overwrite) as w:
        for tr in generate_split(split, cfg, enc):
            w.add_trajectory(tr.traj_id, tr.poses, tr.visual, targets=tr.targets)
        w.finish(text_features=enc.text)
    return path


def build_benchmark(root: str | Path, cfg: SynthConfig, *, overwrite: bool = False,
                    splits: tuple[str, ...] = SPLITS) -> dict[str, Path]:
    """Write ``<root>/<split>/`` feature stores; each appears atomically (StoreWriter).

    Without ``overwrite`` an existing split is an error, checked for all splits before anything
    is generated.
    """
    validate(cfg)
    root = Path(root)
    for split in splits:
        _plan(split, cfg)  # unknown names fail early
        if (root / split).exists() and not overwrite:
            raise FileExistsError(f"{root / split} already exists (pass overwrite=True to rebuild it)")
    enc = Encoders.of(cfg)
    return {split: _write_split(root / split, split, cfg, enc, overwrite) for split in splits}


def _config_mismatch(path: Path, cfg: SynthConfig) -> str | None:
    """Why the store at ``path`` was not built from ``cfg`` (None when it was)."""
    source = FeatureStore.open(path).manifest.get("source", {})
    if source.get("generator") != GENERATOR or source.get("generator_version") != GENERATOR_VERSION:
        return (f"generator {source.get('generator')!r} v{source.get('generator_version')!r}, "
                f"expected {GENERATOR!r} v{GENERATOR_VERSION}")
    have, want = source.get("synth_config"), to_dict(cfg)
    if have == want:
        return None
    if not isinstance(have, dict):
        return "no synth_config recorded"
    keys = sorted(set(have) | set(want))
    diff = [f"{k}: store {have.get(k, '<absent>')!r} vs config {want.get(k, '<absent>')!r}"
            for k in keys if have.get(k) != want.get(k)]
    return "; ".join(diff)


def ensure_benchmark(root: str | Path, cfg: SynthConfig) -> dict[str, Path]:
    """Build the splits that are absent; check that the present ones were built from ``cfg``.

    A present split built from another SynthConfig is an error naming the fields that differ
    (delete the directory or point data.root elsewhere to rebuild).
    """
    validate(cfg)
    root = Path(root)
    missing = []
    for split in SPLITS:
        path = root / split
        if not (path / MANIFEST).is_file():
            missing.append(split)
            continue
        why = _config_mismatch(path, cfg)
        if why is not None:
            raise ValueError(f"{path}: this store was built from a different SynthConfig ({why}); "
                             f"delete {root} to rebuild it, or set data.root to another directory")
    if missing:
        build_benchmark(root, cfg, splits=tuple(missing))
    return {split: root / split for split in SPLITS}


def describe_split(path: str | Path) -> dict:
    """Sizes of a built split (for reports): trajectories, frames, goals, instructions, targets."""
    store = FeatureStore.open(path)
    counts = store.counts
    return {k: counts[k] for k in ("trajectories", "frames", "pose_rows", "goals", "targets", "instructions")}
