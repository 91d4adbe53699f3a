"""Grain pipelines over a feature store: endless training batches and the fixed evaluation set.

Training (``train_dataset``): the usable goals of a store, a fresh permutation each epoch; every
visit re-draws a goal's sample by the authors' sampler (instruction, arrival, start, noise) from
an RNG keyed by (seed, element index) (``TrainBatches``). The iterator is deterministic for a seed
and resumes exactly from ``get_state()`` (saved in the orbax checkpoint).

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
import hashlib
import json
import os
import sys
import warnings
import zipfile
from collections.abc import Iterator, Sequence
from pathlib import Path

import grain
import numpy as np

from urbannav_jax import atomic
from urbannav_jax.config import DataConfig, SamplerConfig
from urbannav_jax.data.batch import SAMPLE_FIELDS, Batch
from urbannav_jax.data.frames import FrameSource, frame_source
from urbannav_jax.data.extensions import MIXED_INDEX, MixedSource, StartRule, StreamExtension
from urbannav_jax.data.sampling import (
    SampleSpec,
    SampleSpecs,
    build_samples,
    draw_spec,
    draw_specs,
    input_noise,
    specs_of,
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
    """Endless training batches: item ``k`` is this process's rows (``process_index * batch_size``
    onwards) of global batch ``k`` (``batch_size * process_count`` rows), so P processes of B rows
    read what one process of P * B rows would.

    The stream is the one Grain's per-element composition gives (source -> shuffle(seed) ->
    repeat -> random_map -> batch), element for element: element ``e`` of epoch ``e // N`` is goal
    ``index_shuffle(e % N)`` of that epoch's permutation of the N usable goals, and its draws (the
    authors' sampler's instruction, arrival and start, then each ``StartRule``'s, then the input
    noise) come from the generator Grain's ``RngPool`` keys by ``e``. With a ``MixedSource``,
    element ``j`` of the stream is one of its samples when ``floor((j + 1) * share)`` steps up, and
    the drawn elements keep their own count.

    Why not the composition itself: its layers and their statistics, run for every sample, took
    about half of its 4.2 ms per 64-sample batch here; without them the loader is 1.22x (the rest is
    the draws, which keep the stream the authors' sampler's; docs/performance.md). It is also
    where the research projects' stream extensions plug in (``data/extensions.py``). Grain still
    runs the iterator, its prefetch and worker processes, and the checkpointable state
    (``{"next_index": k}``, as before).
    """

    def __init__(self, store: FeatureStore, cfg: SamplerConfig, goals: np.ndarray, *, seed: int,
                 batch_size: int, process_index: int = 0, process_count: int = 1,
                 frames: FrameSource | None = None, extensions: Sequence[StreamExtension] = ()):
        super().__init__()
        self.store, self.cfg, self.goals, self.frames = store, cfg, goals, frames
        self.rows = batch_size
        self.global_rows, self.first_row = batch_size * process_count, batch_size * process_index
        self.start_rules = [e for e in extensions if isinstance(e, StartRule)]
        mixed = [e for e in extensions if isinstance(e, MixedSource) and e.share > 0]
        if len(mixed) > 1:
            raise ValueError(f"{', '.join(m.where for m in mixed)}: expected at most one mixed-in sample source")
        self.mixed = mixed[0] if mixed else None
        self.share = self.mixed.share if self.mixed is not None else 0.0
        # the seeds the composition used: its shuffle's, its random_map's, the mixed source's
        self.shuffle_seed = int(seed)
        self.draws = grain.experimental.RngPool(int(np.random.SeedSequence([seed, 0]).generate_state(1)[0]))
        self.mixed_seed = int(np.random.SeedSequence([seed, 1]).generate_state(1)[0])
        self.mixed_draws = grain.experimental.RngPool(self.mixed_seed)

    def __len__(self) -> int:
        return sys.maxsize  # endless, as Grain's repeat(None)

    def __str__(self) -> str:
        return f"TrainBatches(goals={len(self.goals)}, rows={self.rows} of {self.global_rows})"

    def __getitem__(self, k):
        if isinstance(k, slice):
            return self.slice(k)
        first = int(k) * self.global_rows + self.first_row
        specs, noise, drawn_at, mixed, mixed_at = [], [], [], [], []
        for row, j in enumerate(range(first, first + self.rows)):
            before = _mixed_before(j, self.share)
            if _mixed_before(j + 1, self.share) > before:
                mixed.append(before)
                mixed_at.append(row)
                continue
            spec, eps = self._draw(j - before)
            specs.append(spec)
            noise.append(eps)
            drawn_at.append(row)
        fields = {}
        if specs:
            fields = build_samples(self.store, specs_of(specs), None if noise[0] is None else np.stack(noise), self.cfg)
        index = np.full(self.rows, MIXED_INDEX, np.int64)
        index[drawn_at] = [spec.goal_index for spec in specs]
        if mixed:
            fields = self._with_mixed(fields, drawn_at, mixed, mixed_at)
        image = None
        if self.frames is not None:
            image = np.stack([current_frame(self.frames, spec, self.cfg) for spec in specs])
        return Batch(**fields, weight=np.ones(self.rows, np.float32), index=index, image=image)

    def _draw(self, d: int) -> tuple[SampleSpec, np.ndarray | None]:
        """The spec and input noise of drawn element ``d``, from its own generator."""
        goal = self.goals[_shuffled(d, len(self.goals), self.shuffle_seed)]
        rng = self.draws.acquire_rng(d)
        try:
            spec = draw_spec(self.store, int(goal), rng, self.cfg)
            for rule in self.start_rules:
                spec = rule(spec, rng)
            return spec, input_noise(rng, self.cfg)
        finally:
            self.draws.release_rng(rng)

    def _with_mixed(self, fields: dict, drawn_at: list[int], mixed: list[int], mixed_at: list[int]) -> dict:
        """The batch's mixed-in rows, in their own endless permuted order, placed among the drawn
        ones, with the sampler's input noise on their past (each from its own generator)."""
        n = len(self.mixed)
        extra = self.mixed.rows(np.array([_shuffled(m, n, self.mixed_seed) for m in mixed], np.int64))
        if self.cfg.input_noise > 0:
            eps = []
            for m in mixed:
                rng = self.mixed_draws.acquire_rng(m)
                eps.append(rng.normal(0.0, self.cfg.input_noise, (self.cfg.context, 2)))
                self.mixed_draws.release_rng(rng)
            extra["past"] = (extra["past"] + np.stack(eps)).astype(np.float32)
        out = {}
        for key in SAMPLE_FIELDS:
            like = fields[key] if drawn_at else extra[key]
            a = np.empty((self.rows,) + like.shape[1:], like.dtype)
            if drawn_at:
                a[drawn_at] = fields[key]
            a[mixed_at] = extra[key]
            out[key] = a
        return out


def _mixed_before(j: int, share: float) -> int:
    """Mixed-in elements among the stream's first ``j``: ``floor(j * share)``."""
    return int(j * share + 1e-9) if share > 0 else 0


def _shuffled(i: int, n: int, seed: int) -> int:
    """Element ``i`` of an endless stream over ``n`` items, as Grain's ``shuffle(seed).repeat()``
    orders it: a permutation per epoch, seeded ``seed + epoch``."""
    epoch, pos = divmod(i, n)
    return grain.experimental.index_shuffle(pos, max_index=n - 1, seed=(seed + epoch) % 2**32, rounds=4)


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
                  extensions: Sequence[StreamExtension] = ()) -> grain.IterDataset:
    """Endless training batches: ``Batch`` of numpy arrays with ``batch_size`` rows (this
    process's part of the global batch ``batch_size * process_count``).

    ``TrainBatches`` draws them (its docstring has the stream). Every process reads the whole store
    (the same data path everywhere); each builds only its rows of the global batch, so P processes
    of ``batch_size`` rows yield what one process of ``P * batch_size`` would. ``num_workers > 0``
    adds Grain multiprocessing prefetch (same batches; the iterator state stays checkpointable);
    ``read_options`` default: ``DEFAULT_READ_OPTIONS``. ``with_image`` fills ``Batch.image`` from
    ``frames`` (default: ``data.frames=auto`` for this store). ``extensions``: the research
    projects' changes to the stream (``data/extensions.py``: start rules, a mixed-in sample
    source), as deterministic and resumable as the stream without them.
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
    for e in extensions:
        if isinstance(e, MixedSource) and e.share > 0 and with_image:
            raise ValueError(f"{e.where}: mixed-in samples hold features only; a policy that reads "
                             "pixels cannot train on them")
    ds = TrainBatches(store, sampler_cfg, goals, seed=seed, batch_size=batch_size, process_index=process_index,
                      process_count=process_count, frames=_image_source(store, with_image, frames),
                      extensions=extensions)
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
