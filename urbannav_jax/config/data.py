"""Where the data comes from: the feature stores (``data``), the embedded benchmark (``synth``)
and the authors' sampler (``sampler``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from urbannav_jax.config.fields import NON_NEGATIVE, POSITIVE, UNIT_CLOSED, UNIT_OPEN, knob, non_negative


@dataclass(frozen=True)
class DataConfig:
    root: str = "data"  # directory that holds the feature stores
    dataset: str = "urbannav_synth"  # store name under root; "urbannav_synth" is built on demand
    train_split: str = "train"
    eval_splits: tuple[str, ...] = knob(("test_seen", "test_unseen"), resumable=True)
    val_fraction: float = knob(0.1, UNIT_OPEN)  # authors: 90% of the shuffled train list trains, 10% validates
    val_seed: int = 0
    eval_seed: int = knob(0, resumable=True)  # seed of the fixed evaluation set beside each store
    max_train_trajectories: int = knob(0, non_negative("0 = all"))  # 0 = all; the data-scaling check trains on a prefix
    num_workers: int = knob(0, NON_NEGATIVE, resumable=True)  # Grain multiprocessing workers (0 = main process)
    # Pixels of the current frame, read only by the film_image policy (urbannav_jax.data.frames):
    # "store" = the store's frames array; "layout" = <frames_dir>/<traj_id>/<frame:04d>.jpg;
    # "synth" = rendered from the embedded benchmark's scene; "auto" = store if it has frames,
    # else synth for the embedded benchmark, else an error asking for data.frames_dir.
    frames: Literal["auto", "store", "layout", "synth"] = "auto"
    frames_dir: str = ""  # root of the official frame folders (frames=layout, or auto without store frames)
    frame_size: int = knob(224, POSITIVE)  # S of the (S, S, 3) uint8 current-frame image
    # Check each store's files against its manifest before training: first_use hashes once and
    # records it in <store>/.verified.json (rehashing a file whose size or mtime changed);
    # always rehashes on every run; never trusts the files.
    verify: Literal["first_use", "always", "never"] = knob("first_use", resumable=True)


@dataclass(frozen=True)
class SynthConfig:
    """The embedded procedural benchmark (urbannav_jax.synth); built in <= 60 s on 2 CPU cores
    (benchmarks/bench_synth.py). Same config -> byte-identical stores."""

    seed: int = 0
    train_cities: int = knob(10, POSITIVE)
    walks_per_city: int = knob(48, POSITIVE)  # training walks per training city (10 x 48 = 480 trajectories)
    test_seen_walks_per_city: int = knob(8, POSITIVE)  # new walks in the training cities (80 trajectories)
    test_unseen_cities: int = knob(4, POSITIVE)  # new cities, drawn from their own seed stream
    test_unseen_walks_per_city: int = knob(16, POSITIVE)  # 64 trajectories
    duration_s: int = knob(120, POSITIVE)  # a clip, as in the real data: 600 poses at 5 Hz, 120 frames at 1 Hz
    d_v: int = knob(768, POSITIVE)  # visual feature width (DINOv2-B/14 size): above the 725-d scene vector, so
    # the fixed projection loses nothing (at 384 the text-blind control caught up on test_unseen)
    d_t: int = knob(512, POSITIVE)  # text feature width (CLIP ViT-B/32 size)
    city_blocks: int = knob(6, POSITIVE)  # blocks per side of a city's square street grid (40-80 m street pitch)
    landmark_spacing: float = knob(16.0, POSITIVE)  # mean metres between landmark centres along a block face
    pedestrians_per_block: float = knob(3.0, NON_NEGATIVE)
    goal_radius: float = knob(6.0, POSITIVE)  # metres: a landmark passed this close becomes a goal (label key)
    max_instructions_per_goal: int = knob(3, POSITIVE)  # each goal gets 1..max distinct instructions
    noisy_instruction_share: float = knob(0.15, UNIT_CLOSED)  # wrong attribute and/or filler words
    # std of the Gaussian noise on each visual feature (features ~unit RMS)
    feature_noise: float = knob(0.1, NON_NEGATIVE)
    text_noise: float = knob(0.05, NON_NEGATIVE)  # std of the per-string noise on each text feature (~unit RMS)
    # std (metres) after 1 s of the random-walk pose drift; grows with sqrt(t)
    vo_drift: float = knob(0.0, NON_NEGATIVE)
    vo_noise: float = knob(0.02, NON_NEGATIVE)  # metres of white pose noise


@dataclass(frozen=True)
class SamplerConfig:
    """The authors' sampler (docs/REFERENCE.md, "Sampler")."""

    context: int = knob(8, POSITIVE)
    pred: int = knob(8, POSITIVE)
    pose_stride: int = knob(5, POSITIVE)  # 5 Hz poses -> 1 Hz
    search_lower: int = knob(10, POSITIVE)
    search_upper: int = knob(60, POSITIVE)
    arrived_threshold: float = knob(5.0, NON_NEGATIVE)  # metres
    arrived_prob: float = knob(0.3, UNIT_CLOSED)
    input_noise: float = knob(0.1, NON_NEGATIVE)  # sigma on the normalised past poses
    min_step_scale: float = knob(0.01, POSITIVE)
    eval_input_noise: bool = True  # the authors' test loader adds the noise too (seeded here)
