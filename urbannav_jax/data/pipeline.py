"""Grain pipelines over a feature store: endless training batches and the fixed evaluation set.

Training (``train_dataset``): the usable goals of a store, a fresh permutation each epoch; every
visit re-draws a goal's sample by the authors' sampler (instruction, arrival, start, noise), a
global batch at a time from an RNG keyed by (seed, batch index) (``TrainBatches``). The iterator
is deterministic for a seed and resumes exactly from ``get_state()`` (saved in the orbax checkpoint).

Evaluation (``build_eval_set`` / ``ensure_eval_set`` / ``eval_batches``): the sampler's draws are
made once, stored beside the store as an ``.npz`` named by the seed and a hash of the sampler
config, and replayed: every run scores the same samples (the authors' test loader re-draws them
per run). Batches have a fixed shape; the last is padded with ``weight = 0`` rows.

Pixels (``with_image=True``, for the film_image policy): each sample also carries the current
frame (index ``start + context - 1``) from a ``FrameSource`` (``data.frames``), read in the
Grain worker; ``Batch.image`` is None otherwise.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import sys
import warnings
import zipfile
from collections.abc import Iterator
from pathlib import Path

import grain
import numpy as np

from urbannav_jax import atomic
from urbannav_jax.config import DataConfig, SamplerConfig
from urbannav_jax.data.batch import SAMPLE_FIELDS, Batch
from urbannav_jax.data.frames import FrameSource, frame_source
from urbannav_jax.data.recorded import RECORDED_INDEX, RecordedSamples
from urbannav_jax.data.sampling import (
    SampleSpecs,
    build_samples,
    decision_starts,
    draw_specs,
    input_noise,
    usable_goals,
)
from urbannav_jax.data.store import FeatureStore, StoreError

# ----------------------------------------------------------------------------- splits


def split_trajectories(store: FeatureStore, *, val_fraction: float, seed: int,
                       max_train_trajectories: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(train, val) trajectory indices of a store: a seeded shuffle of all its trajectories, the
    first ``int(N * (1 - val_fraction))`` train, the rest validate (the authors shuffle the train
    list and cut at ``int(len * 0.9)``, before their dataset drops unusable trajectories).

    ``max_train_trajectories > 0`` keeps a prefix of the shuffled training part, so the smaller
    sets of a data-scaling run are nested in the larger ones and the validation set is unchanged.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    n = store.num_trajectories
    perm = np.random.default_rng(seed).permutation(n).astype(np.int64)
    n_train = int(n * (1.0 - val_fraction))
    train, val = perm[:n_train], perm[n_train:]
    if max_train_trajectories > 0:
        train = train[:max_train_trajectories]
    return train, val


# ----------------------------------------------------------------------------- training


class GoalSource(grain.sources.RandomAccessDataSource):
    """The usable goals of a store (optionally of a trajectory subset); element i = goal row."""

    def __init__(self, store: FeatureStore, cfg: SamplerConfig, trajectories: np.ndarray | None = None):
        self.goals = usable_goals(store, cfg, trajectories)
        self._where = str(store.path)

    def __len__(self) -> int:
        return int(self.goals.shape[0])

    def __getitem__(self, i: int) -> np.int64:
        return self.goals[i]

    def __repr__(self) -> str:
        return f"GoalSource({self._where!r}, goals={len(self)})"


def _image_source(store: FeatureStore, with_image: bool, frames: FrameSource | None) -> FrameSource | None:
    if not with_image:
        return None
    return frames if frames is not None else frame_source(DataConfig(), store)


def current_frame(frames: FrameSource, spec, cfg: SamplerConfig) -> np.ndarray:
    """(S, S, 3) uint8 pixels of a sample's current frame, the frame of ``obs[-1]``."""
    return frames(spec.traj, spec.start + cfg.context - 1)


class TrainBatches(grain.MapDataset):
    """Endless training batches drawn a global batch at a time: item ``k`` is this process's rows
    (``process_index * batch_size`` onwards) of global batch ``k`` (``batch_size * process_count``
    rows), so P processes of B rows read what one process of P * B rows would.

    The stream: element ``e`` of epoch ``e // N`` is goal ``perm[e % N]`` of that epoch's own
    permutation of the N usable goals (a fresh one per epoch); global batch ``k`` holds elements
    ``k * G ..`` (G rows, fewer when recorded rows are mixed in) and makes its draws from one
    generator keyed by (seed, k), vectorised over the batch in this order: the recorded rows'
    places (only with recorded samples), the authors' sampler's draws (``draw_specs``: instruction,
    arrival, start), the decision draws (only with ``decision_share > 0``), the drawn rows' input
    noise, the recorded rows' input noise. Only the draws a feature needs are made, so the default
    stream is the same with or without them.

    Why a batch at a time instead of Grain's per-element composition (source -> shuffle -> repeat
    -> random_map -> batch): its per-element machinery (an index shuffle, an RNG reset and its
    statistics for every sample) was 3.3 of its 4.2 ms per 64-sample batch here, on the two cores
    the train step's XLA threads need; the same kind of draws, vectorised, take 0.95 ms
    (docs/performance.md). Grain still runs the iterator, its prefetch and worker processes, and
    the checkpointable state (``{"next_index": k}``).
    """

    def __init__(self, store: FeatureStore, cfg: SamplerConfig, goals: np.ndarray, *, seed: int,
                 batch_size: int, process_index: int = 0, process_count: int = 1,
                 frames: FrameSource | None = None, decisions: dict[int, np.ndarray] | None = None,
                 decision_share: float = 0.0, recorded: RecordedSamples | None = None,
                 recorded_share: float = 0.0):
        super().__init__()
        self.store, self.cfg, self.goals, self.frames = store, cfg, goals, frames
        self.seed, self.rows = int(seed), batch_size
        self.global_rows, self.first_row = batch_size * process_count, batch_size * process_index
        self.decisions, self.decision_share = decisions or {}, float(decision_share)
        self.recorded = recorded if recorded is not None and recorded_share > 0 else None
        self.recorded_share = float(recorded_share) if self.recorded is not None else 0.0

    def __len__(self) -> int:
        return sys.maxsize  # endless, as Grain's repeat(None)

    def __str__(self) -> str:
        return f"TrainBatches(goals={len(self.goals)}, rows={self.rows} of {self.global_rows})"

    def __getitem__(self, k):
        if isinstance(k, slice):
            return self.slice(k)
        k, g = int(k), self.global_rows
        rng = np.random.Generator(np.random.Philox(np.random.SeedSequence([self.seed, 1, k])))
        n_rec = _share_floor(k + 1, g, self.recorded_share) - _share_floor(k, g, self.recorded_share)
        is_rec = np.zeros(g, bool)
        if self.recorded is not None:
            is_rec[rng.permutation(g)[:n_rec]] = True
        drawn_first = k * g - _share_floor(k, g, self.recorded_share)
        goals = self.goals[_epoch_order(self.seed, 0, len(self.goals), drawn_first, g - n_rec)]
        specs = draw_specs(self.store, goals, rng, self.cfg)
        if self.decision_share > 0:
            specs = self._decision_starts(specs, rng)
        noise = self._noise(rng, g - n_rec)
        rec_noise = self._noise(rng, n_rec) if self.recorded is not None else None

        mine = slice(self.first_row, self.first_row + self.rows)  # this process's rows only from here
        drawn_rows = np.flatnonzero(~is_rec)
        take = (drawn_rows >= mine.start) & (drawn_rows < mine.stop)
        specs = SampleSpecs(*(a[take] for a in specs))
        fields = build_samples(self.store, specs, None if noise is None else noise[take], self.cfg)
        index = np.full(self.rows, RECORDED_INDEX, np.int64)
        local_drawn = drawn_rows[take] - mine.start
        index[local_drawn] = specs.goal_index
        if self.recorded is not None and is_rec[mine].any():
            fields = self._with_recorded(fields, k, is_rec, rec_noise, mine, local_drawn)
        image = None
        if self.frames is not None:
            image = np.stack([current_frame(self.frames, specs[i], self.cfg) for i in range(len(specs))])
        return Batch(**fields, weight=np.ones(self.rows, np.float32), index=index, image=image)

    def _decision_starts(self, specs: SampleSpecs, rng: np.random.Generator) -> SampleSpecs:
        """``decision_share``: a non-arrival sample of a goal with decision windows
        (``decision_starts``) takes its start among them with that probability."""
        u, v = rng.random(len(specs)), rng.random(len(specs))
        start = specs.start.copy()
        for i, goal in enumerate(specs.goal_index.tolist()):
            options = self.decisions.get(goal)
            if options is not None and not specs.arrived[i] and u[i] < self.decision_share:
                start[i] = options[int(v[i] * len(options))]
        return SampleSpecs(specs.traj, specs.goal_index, specs.target_row, start, specs.arrived)

    def _noise(self, rng: np.random.Generator, n: int) -> np.ndarray | None:
        if self.cfg.input_noise <= 0:
            return None
        return rng.normal(0.0, self.cfg.input_noise, size=(n, self.cfg.context, 2))

    def _with_recorded(self, fields: dict, k: int, is_rec: np.ndarray, noise: np.ndarray | None,
                       mine: slice, local_drawn: np.ndarray) -> dict:
        """The batch's recorded rows (``recorded_share`` of the stream, in their own endless
        permuted order) placed among the drawn ones, with the sampler's input noise on their past."""
        first = _share_floor(k, self.global_rows, self.recorded_share)
        rec_rows = np.flatnonzero(is_rec)
        take = (rec_rows >= mine.start) & (rec_rows < mine.stop)
        order = _epoch_order(self.seed, 2, len(self.recorded), first, len(rec_rows))[take]
        rec = {key: self.recorded.arrays[key][order] for key in SAMPLE_FIELDS}
        if noise is not None:
            rec["past"] = (rec["past"] + noise[take]).astype(np.float32)
        out = {}
        for key in SAMPLE_FIELDS:
            a = np.empty((self.rows,) + fields[key].shape[1:], fields[key].dtype)
            a[local_drawn] = fields[key]
            a[rec_rows[take] - mine.start] = rec[key]
            out[key] = a
        return out


def _share_floor(k: int, rows: int, share: float) -> int:
    """Recorded rows in the stream's first ``k`` global batches: ``floor(k * rows * share)``."""
    return int(np.floor(k * rows * share + 1e-9)) if share > 0 else 0


def _epoch_order(seed: int, stream: int, n: int, first: int, count: int) -> np.ndarray:
    """Positions ``first .. first + count`` of an endless stream over ``n`` items: each epoch a
    fresh permutation keyed by (seed, stream, epoch)."""
    e = first + np.arange(count, dtype=np.int64)
    epoch, pos = e // n, e % n
    out = np.empty(count, np.int64)
    for ep in np.unique(epoch).tolist():
        m = epoch == ep
        out[m] = _permutation(seed, stream, n, ep)[pos[m]]
    return out


@functools.lru_cache(maxsize=4)  # a batch reads one epoch's permutation, or two at an epoch's end
def _permutation(seed: int, stream: int, n: int, epoch: int) -> np.ndarray:
    return np.random.Generator(np.random.Philox(np.random.SeedSequence([seed, stream, epoch]))).permutation(n)


# One prefetch thread: it overlaps sampling with the train step, while more threads only fight
# over the GIL (measured on 2 cores: 16 threads 3.2k samples/s, 1 thread 5.4k).
DEFAULT_READ_OPTIONS = grain.ReadOptions(num_threads=1, prefetch_buffer_size=4)


def num_usable_goals(store: FeatureStore, sampler_cfg: SamplerConfig, trajectories: np.ndarray | None = None) -> int:
    """Elements of one training epoch (all processes together)."""
    return int(usable_goals(store, sampler_cfg, trajectories).shape[0])


def example_batch(store: FeatureStore, sampler_cfg: SamplerConfig, batch_size: int, *,
                  with_image: bool = False, frames: FrameSource | None = None) -> Batch:
    """A real, deterministic, noise-free batch of the training shapes (for init and compiling);
    ``with_image``/``frames`` as in ``train_dataset``."""
    goals = usable_goals(store, sampler_cfg)
    if len(goals) == 0:
        raise ValueError(f"{store.path}: no usable goals for the sampler config")
    goals = np.resize(goals, batch_size)  # cycles when the store has fewer goals than a batch
    specs = draw_specs(store, goals, np.random.default_rng(0), sampler_cfg)
    fields = build_samples(store, specs, None, sampler_cfg)
    source = _image_source(store, with_image, frames)
    image = None if source is None else np.stack([current_frame(source, specs[i], sampler_cfg)
                                                  for i in range(batch_size)])
    return Batch(**fields, weight=np.ones(batch_size, np.float32), index=goals, image=image)


def train_dataset(store: FeatureStore, sampler_cfg: SamplerConfig, *, seed: int, batch_size: int,
                  trajectories: np.ndarray | None = None, process_index: int = 0, process_count: int = 1,
                  num_workers: int = 0, read_options: grain.ReadOptions | None = None,
                  with_image: bool = False, frames: FrameSource | None = None,
                  decision_share: float = 0.0, recorded: RecordedSamples | None = None,
                  recorded_share: float = 0.0) -> grain.IterDataset:
    """Endless training batches: ``Batch`` of numpy arrays with ``batch_size`` rows (this
    process's part of the global batch ``batch_size * process_count``).

    ``TrainBatches`` draws them (its docstring has the stream). Every process reads the whole store
    (the same data path everywhere); each builds only its rows of the global batch, so P processes
    of ``batch_size`` rows yield what one process of ``P * batch_size`` would. ``num_workers > 0``
    adds Grain multiprocessing prefetch (same batches; the iterator state stays checkpointable);
    ``read_options`` default: ``DEFAULT_READ_OPTIONS``. ``with_image`` fills ``Batch.image`` from
    ``frames`` (default: ``data.frames=auto`` for this store). ``decision_share``
    (``train.decision_share``): a non-arrival sample of a goal that has decision windows
    (``decision_starts``) takes its start among them with that probability. ``recorded``: this
    share of the samples (``train.dagger_share``) comes from these, permuted and repeated on their
    own, so the stream is as deterministic and resumable as without them.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    goals = usable_goals(store, sampler_cfg, trajectories)
    if len(goals) == 0:
        raise ValueError(f"{store.path}: no usable goals for the sampler config "
                         f"(context {sampler_cfg.context}, search [{sampler_cfg.search_lower}, "
                         f"{sampler_cfg.search_upper}]); {store.num_goals} goals in the store")
    if len(goals) < batch_size * process_count:
        raise ValueError(f"{store.path}: {len(goals)} usable goals, fewer than one global batch of "
                         f"{batch_size * process_count}")
    if recorded is not None and recorded_share > 0 and with_image:
        raise ValueError(f"{recorded.path}: recorded samples hold features only; a policy that reads "
                         "pixels cannot train on them")
    decisions = decision_starts(store, goals, sampler_cfg) if decision_share > 0 else None
    ds = TrainBatches(store, sampler_cfg, goals, seed=seed, batch_size=batch_size, process_index=process_index,
                      process_count=process_count, frames=_image_source(store, with_image, frames),
                      decisions=decisions, decision_share=decision_share, recorded=recorded,
                      recorded_share=recorded_share)
    it = ds.to_iter_dataset(read_options or DEFAULT_READ_OPTIONS)
    if num_workers > 0:
        it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=num_workers))
    return _PortableState(it, num_workers)


class _PortableState(grain.IterDataset):
    """The pipeline with iterator states that do not depend on ``num_workers``.

    State = ``{"next_index": batches consumed}``. With workers, Grain hands batch k to worker
    ``k % N`` and records each worker's own count; these convert both ways, so a run saved with
    one ``data.num_workers`` resumes exactly with another.
    """

    def __init__(self, parent: grain.IterDataset, num_workers: int):
        super().__init__(parent)
        self.num_workers = num_workers

    def __iter__(self) -> grain.DatasetIterator:
        return _PortableStateIterator(self._parent.__iter__(), self.num_workers)

    def __str__(self) -> str:
        return f"PortableState(num_workers={self.num_workers})"


def _batches_consumed(state: dict) -> int:
    if "next_index" in state:
        return int(state["next_index"])
    workers = state.get("iterators_in_use_states")
    if (not isinstance(workers, list) or any("next_index" not in w for w in workers)
            or any(state.get("exhausted", [])) or state.get("future_states")):
        raise ValueError(f"unrecognised training-iterator state {state!r}")
    return sum(int(w["next_index"]) for w in workers)


def _state_for(consumed: int, num_workers: int) -> dict:
    if num_workers == 0:
        return {"next_index": consumed}
    n = num_workers
    return {"next_index_in_cycle": consumed % n, "next_index_in_datasets": n,
            "iterators_in_use_indices": list(range(n)),
            "iterators_in_use_states": [{"next_index": max(0, -(-(consumed - i) // n))} for i in range(n)],
            "exhausted": [0] * n, "future_states": {}}


class _PortableStateIterator(grain.DatasetIterator):
    def __init__(self, parent: grain.DatasetIterator, num_workers: int):
        super().__init__(parent)
        self.num_workers = num_workers

    def __next__(self) -> Batch:
        return next(self._parent)

    def get_state(self) -> dict:
        return {"next_index": _batches_consumed(self._parent.get_state())}

    def set_state(self, state: dict) -> None:
        self._parent.set_state(_state_for(_batches_consumed(state), self.num_workers))

    def close(self) -> None:
        self._parent.close()


# ----------------------------------------------------------------------------- evaluation

_FINGERPRINT_ARRAYS = ("traj_len", "goal_traj", "goal_t", "goal_target_offset", "goal_target_count",
                       "target_distance")


def store_fingerprint(store: FeatureStore) -> str:
    """Hash of the tables the sampler's draws depend on (not the features: re-encoding keeps it)."""
    arrays = store.manifest["arrays"]
    return hashlib.sha256("".join(arrays[k]["sha256"] for k in _FINGERPRINT_ARRAYS).encode()).hexdigest()[:16]


def _eval_key(cfg: SamplerConfig, samples_per_goal: int, trajectories: np.ndarray | None) -> str:
    key = {"sampler": dataclasses.asdict(cfg), "samples_per_goal": samples_per_goal,
           "trajectories": None if trajectories is None else hashlib.sha256(
               np.asarray(trajectories, dtype="<i8").tobytes()).hexdigest()}
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:12]


@dataclasses.dataclass(frozen=True)
class EvalSet:
    """The evaluation tuples, drawn once: specs (N,) and a per-sample noise seed (N,) int64."""

    specs: SampleSpecs
    noise_seed: np.ndarray
    seed: int
    key: str  # hash of the sampler config, samples_per_goal and the trajectory subset
    fingerprint: str  # store_fingerprint of the store it was drawn from

    def __len__(self) -> int:
        return len(self.specs)


def build_eval_set(store: FeatureStore, sampler_cfg: SamplerConfig, seed: int, samples_per_goal: int = 1,
                   trajectories: np.ndarray | None = None) -> EvalSet:
    """Draw ``samples_per_goal`` specs for every usable goal (store order), and their noise seeds."""
    if samples_per_goal < 1:
        raise ValueError(f"samples_per_goal must be >= 1, got {samples_per_goal}")
    goals = np.repeat(usable_goals(store, sampler_cfg, trajectories), samples_per_goal)
    rng = np.random.default_rng(seed)
    specs = draw_specs(store, goals, rng, sampler_cfg)
    noise_seed = rng.integers(0, np.iinfo(np.int64).max, size=len(goals), dtype=np.int64)
    return EvalSet(specs, noise_seed, seed, _eval_key(sampler_cfg, samples_per_goal, trajectories),
                   store_fingerprint(store))


def eval_set_path(store_dir: str | os.PathLike, sampler_cfg: SamplerConfig, seed: int, *,
                  samples_per_goal: int = 1, trajectories: np.ndarray | None = None) -> Path:
    """``<store_dir>/eval_set-seed<seed>-<hash>.npz``: a changed sampler config (or subset, or
    samples_per_goal) names a different file, so a stale set is never reused."""
    key = _eval_key(sampler_cfg, samples_per_goal, trajectories)
    return Path(store_dir) / f"eval_set-seed{seed}-{key}.npz"


def save_eval_set(path: str | os.PathLike, eval_set: EvalSet) -> Path:
    """Write atomically (temp file, then rename)."""
    meta = {"seed": eval_set.seed, "key": eval_set.key, "fingerprint": eval_set.fingerprint}
    with atomic.replacing(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, meta=np.array(json.dumps(meta)), noise_seed=eval_set.noise_seed,
                 **{k: getattr(eval_set.specs, k) for k in SampleSpecs._fields})
    return Path(path)


def load_eval_set(path: str | os.PathLike) -> EvalSet:
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            specs = SampleSpecs(**{k: z[k] for k in SampleSpecs._fields})
            noise_seed = z["noise_seed"]
        seed, key, fingerprint = int(meta["seed"]), str(meta["key"]), str(meta["fingerprint"])
    except (OSError, KeyError, ValueError, TypeError, zipfile.BadZipFile) as e:
        raise StoreError(f"{path}: not a readable evaluation set: {e}") from None
    n = len(specs.traj)
    if any(len(a) != n for a in (*specs, noise_seed)):
        raise StoreError(f"{path}: evaluation set arrays have different lengths")
    return EvalSet(specs, noise_seed, seed, key, fingerprint)


def ensure_eval_set(store: FeatureStore, store_dir: str | os.PathLike, sampler_cfg: SamplerConfig, seed: int,
                    *, samples_per_goal: int = 1, trajectories: np.ndarray | None = None) -> EvalSet:
    """Load the stored evaluation set for this (store, config, seed), or draw and save it.

    A file whose store fingerprint no longer matches (the store was rebuilt in place) is redrawn.
    A directory that cannot be written (a read-only dataset) gets a warning: the set is drawn
    from the same seed every time, so it is still the same set, just not cached.
    """
    path = eval_set_path(store_dir, sampler_cfg, seed, samples_per_goal=samples_per_goal,
                         trajectories=trajectories)
    if path.is_file():
        try:
            es = load_eval_set(path)
        except StoreError as e:  # a cache, drawn from the seed: redrawing gives the same set
            warnings.warn(f"{e}; drawing it again", stacklevel=2)
        else:
            if es.fingerprint == store_fingerprint(store) and es.seed == seed:
                return es
    es = build_eval_set(store, sampler_cfg, seed, samples_per_goal, trajectories)
    try:
        save_eval_set(path, es)
    except OSError as e:
        warnings.warn(f"{path}: evaluation set not cached ({e})", stacklevel=2)
    return es


def num_eval_batches(eval_set: EvalSet, batch_size: int, process_count: int = 1) -> int:
    """Batches ``eval_batches`` yields on each process."""
    return -(-len(eval_set) // (batch_size * process_count))


def eval_batches(store: FeatureStore, eval_set: EvalSet, sampler_cfg: SamplerConfig, batch_size: int, *,
                 process_index: int = 0, process_count: int = 1, with_image: bool = False,
                 frames: FrameSource | None = None) -> Iterator[Batch]:
    """Fixed-shape batches over the evaluation set, in order; the last is padded (weight 0,
    index -1, a copy of a real row so every value stays finite).

    Input noise comes from each sample's stored seed (none if ``sampler_cfg.eval_input_noise`` is
    False). ``batch_size`` is per process, as in ``train_dataset``: global batch k holds rows
    ``[k * batch_size * process_count, ...)``, process p yields its p-th slice of ``batch_size``
    rows, and every process yields the same number of batches. ``with_image``/``frames`` as in
    ``train_dataset``.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if eval_set.fingerprint != store_fingerprint(store):
        raise StoreError(f"{store.path}: the evaluation set was drawn from a different store")
    source = _image_source(store, with_image, frames)
    return _eval_batches(store, eval_set, sampler_cfg, batch_size, process_index, process_count, source)


def _eval_batches(store: FeatureStore, eval_set: EvalSet, sampler_cfg: SamplerConfig, batch_size: int,
                  process_index: int, process_count: int, frames: FrameSource | None) -> Iterator[Batch]:
    step = batch_size * process_count  # rows of one global batch
    n = len(eval_set)
    noisy = sampler_cfg.eval_input_noise and sampler_cfg.input_noise > 0

    for b in range(num_eval_batches(eval_set, batch_size, process_count)):
        rows = b * step + process_index * batch_size + np.arange(batch_size)
        real = rows[rows < n]
        # Padding repeats the last real row, noise and all (a process with none: the set's last, clean).
        take = np.concatenate([real, np.full(batch_size - len(real), real[-1] if len(real) else n - 1)])
        specs = SampleSpecs(*(np.asarray(a)[take] for a in eval_set.specs))
        noise = None
        if noisy:
            noise = np.stack([input_noise(np.random.default_rng(int(eval_set.noise_seed[i])), sampler_cfg)
                              for i in take])
            if not len(real):
                noise[:] = 0.0
        fields = build_samples(store, specs, noise, sampler_cfg)
        image = None if frames is None else np.stack([current_frame(frames, specs[i], sampler_cfg)
                                                      for i in range(batch_size)])
        yield Batch(**fields, weight=(rows < n).astype(np.float32),
                    index=np.where(rows < n, rows, -1).astype(np.int64), image=image)
