"""How a run trains: the losses (``loss``), AdamW (``optim``), the loop (``train``) and the
processes of a multi-host job (``dist``)."""

from __future__ import annotations

import typing
from dataclasses import dataclass
from typing import Any, Literal

from urbannav_jax.config.fields import (
    NON_NEGATIVE,
    POSITIVE,
    UNIT_CLOSED,
    UNIT_OPEN,
    Rule,
    at_least,
    knob,
    non_negative,
)

# The controls the main job can train beside the policy, and the metric that keeps the best checkpoint.
Control = Literal["text_blind"]
BestMetric = Literal["", "AOE", "MAOE", "ADE", "MADE", "WF", "arrival_acc"]  # train.best_metric
CONTROLS: tuple[str, ...] = typing.get_args(Control)


def _step_window(spec: str) -> tuple[int, int] | None:
    start, sep, stop = spec.partition(":")
    if not sep or not start.strip().isdigit() or not stop.strip().isdigit():
        return None
    window = int(start), int(stop)
    return window if window[0] < window[1] else None


def profile_window(cfg: Any) -> tuple[int, int] | None:
    """``train.profile`` as (START, STOP) steps, or None when it is off."""
    return _step_window(cfg.train.profile) if cfg.train.profile else None


STEP_WINDOW = Rule(lambda v: v == "" or _step_window(v) is not None,
                   "'' (off) or 'START:STOP' with 0 <= START < STOP, e.g. 100:110")


@dataclass(frozen=True)
class LossConfig:
    """The losses (docs/REFERENCE.md, "Losses"). Defaults: the authors' code and training config."""

    w_reg: float = knob(1.0, NON_NEGATIVE)
    w_ori: float = knob(5.0, NON_NEGATIVE)
    w_arr: float = knob(1.0, NON_NEGATIVE)
    w_hall: float = knob(0.1, NON_NEGATIVE)
    w_heading: float = knob(1.0, NON_NEGATIVE)  # orientation head vs GT motion headings; 0 = the authors' loss exactly
    # model.policy=nomad_clip: noise-prediction MSE (NoMaD: 1 - alpha, alpha 1e-4)
    w_diffusion: float = knob(1.0, NON_NEGATIVE)
    # model.goal_head: 1 - cos(predicted, true goal direction), goals in view only
    w_goal: float = knob(1.0, NON_NEGATIVE)
    # model.waypoint_modes > 1: cross-entropy of the path scores against the nearest path
    w_mode: float = knob(1.0, NON_NEGATIVE)
    reg_form: Literal["l1", "l2"] = "l1"  # code: L1; paper text: L2
    hall_form: Literal["mse", "l1"] = "mse"  # code: MSE; paper text: L1


@dataclass(frozen=True)
class OptimConfig:
    lr: float = knob(1e-4, POSITIVE)
    weight_decay: float = knob(1e-2, NON_NEGATIVE)
    warmup_steps: int = knob(0, NON_NEGATIVE)
    end_lr_factor: float = knob(0.0, UNIT_CLOSED)  # cosine decays to lr * end_lr_factor over the run's real steps
    b1: float = knob(0.9, UNIT_OPEN)
    b2: float = knob(0.999, UNIT_OPEN)
    grad_clip: float = knob(0.0, non_negative("0 = off"))  # global-norm clip; 0 = off (the authors do not clip)
    # "cosine": warmup, then one cosine over the run's real steps. "authors_cosine": the authors'
    # CosineAnnealingLR(T_max=authors_t_max) stepped once per batch, so the learning rate falls
    # to 0 at step T_max and climbs back by 2 * T_max, periodically (no warmup).
    schedule: Literal["cosine", "authors_cosine"] = "cosine"
    authors_t_max: int = 100  # authors_cosine only: their T_max, the epoch count of their config


@dataclass(frozen=True)
class TrainConfig:
    # Where a run lives is not its identity: a moved or renamed run directory resumes.
    name: str = knob("urbannav", resumable=True)
    run_dir: str = knob("runs", resumable=True)  # the run goes to <run_dir>/<name>
    seed: int = 0  # init and dropout keys (and the data order unless data_seed is set)
    # seed of the training data order (shuffle and sampling); -1 = train.seed. A sweep's members
    # share one data stream, so each member's config records it (urbannav_jax/training/sweep.py)
    data_seed: int = knob(-1, at_least(-1, "-1 = train.seed"))
    batch_size: int = knob(16, POSITIVE)  # global batch
    steps: int = knob(0, non_negative("0 = derive from train.epochs"))  # 0 = derive from epochs
    epochs: float = knob(100.0, POSITIVE)
    # validation every N steps; 0 = only at the end
    eval_every: int = knob(0, non_negative("0 = only at the end"), resumable=True)
    log_every: int = knob(50, POSITIVE, resumable=True)
    checkpoint_every: int = knob(0, non_negative("0 = none"), resumable=True)  # 0 = no intermediate checkpoints
    # stop at this step with a checkpoint (a time-boxed job); rerun to resume
    stop_after: int = knob(0, non_negative("0 = run to the end"), resumable=True)
    keep_checkpoints: int = knob(2, POSITIVE, resumable=True)  # newest step checkpoints kept in checkpoints/
    # keep <run>/best/ (params + best.json) by this validation metric (exact mode; arrival_acc: higher
    # is better, the rest lower); "" = off. Validation runs every train.eval_every and at the end
    best_metric: BestMetric = knob("", resumable=True)
    # fine-tune: start from the params.safetensors of this finished run directory (or its best/ folder),
    # optimizer and data order fresh; "" = from scratch. Ignored once this run has its own checkpoint
    init_from: str = ""
    text_blind: bool = False  # zero the instruction features (the text-blind control)
    # share of training samples whose start is drawn among the goal's decision windows (straight
    # context, a turn ahead, the goal in view of a context frame: projects/grounding/decisions.py)
    # instead of uniformly; 0 = the authors' sampler. Evaluation sets are never reweighted.
    decision_share: float = knob(0.0, UNIT_CLOSED, owner="grounding")
    # a policy's own closed-loop states, labelled with the walkers' way (urbannav dagger
    # writes the .npz): this share of the training samples is drawn from them, the rest from the store
    dagger_samples: str = knob("", owner="grounding")
    dagger_share: float = knob(0.0, UNIT_OPEN, owner="grounding")
    # "bf16": bfloat16 compute (model.dtype=bfloat16 follows), float32 params, optimizer state, loss
    # and metrics; "f32": float32 throughout. Setting either key sets both; contradicting them is an error.
    precision: Literal["f32", "bf16"] = "f32"
    # which ops XLA:CPU hands to YNNPACK in the train step: "default" (XLA's choice: dots and
    # reductions), or "dots" (its reductions cost a fixed overhead per call that dominates a step of
    # small tensors: the small config's step 21 -> 16.4 ms, the official dims' 262 -> 283 ms;
    # docs/performance.md). Speed only, up to float rounding; ignored off the CPU
    cpu_fusions: Literal["default", "dots"] = knob("default", resumable=True)
    controls: tuple[Control, ...] = knob((), resumable=True)  # the main job also trains these
    progress: bool = knob(True, resumable=True)
    # Besides metrics.jsonl (always written): "tensorboard" event files in <run>/tensorboard/
    # (the tensorboard extra), "auto" = those when tensorboardX is installed, "wandb" = a W&B run in
    # <run>/wandb/, offline unless WANDB_MODE is set (the wandb extra), "jsonl" = none.
    log_to: Literal["auto", "jsonl", "tensorboard", "wandb"] = knob("auto", resumable=True)
    # devices of the mesh's "fsdp" axis: params and Adam moments are sharded over them, the batch over
    # all devices; the "data" axis gets the rest (device count / fsdp). 1 = plain data parallel. The
    # checkpoint restores onto any layout, so a resumed run may change it (urbannav_jax/distributed.py)
    fsdp: int = knob(1, at_least(1, "1 = params replicated on every device"), resumable=True)
    # "START:STOP": a jax.profiler trace of steps START+1..STOP (0-based START, as train.stop_after
    # counts) into <run>/profile/, for xprof or TensorBoard's profile plugin (training/profiling.py);
    # "" = off
    profile: str = knob("", STEP_WINDOW, resumable=True)


@dataclass(frozen=True)
class DistConfig:
    """How the processes of a multi-host job find each other (jax.distributed.initialize). Every key
    is resumable: where a job runs is not what it trains. Unset values come from the standard
    environment variables JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID."""

    # auto: initialize when a cluster is detected (TPU pod, SLURM, Open MPI) or a value below (or its
    # environment variable) is set, else run as one process; off: never; explicit: the values below
    initialize: Literal["auto", "off", "explicit"] = knob("auto", resumable=True)
    coordinator_address: str = knob("", resumable=True)  # host:port of process 0
    num_processes: int = knob(0, non_negative("0 = from the environment"), resumable=True)  # 0 = from the environment
    process_id: int = knob(-1, at_least(-1, "-1 = from the environment"), resumable=True)  # -1 = from the environment
