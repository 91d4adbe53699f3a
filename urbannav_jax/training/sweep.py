"""``urbannav sweep``: train every combination of a loss-weight grid in ONE compiled program.

    urbannav sweep --config configs/small.yaml train.steps=300 loss.w_ori=1,5,10 loss.w_hall=0,0.1 train.seed=0,1

A token ``key=v1,v2,...`` whose key is a scalar config field is a grid axis; every other token
is an ordinary override (tuple fields such as ``model.decoder_dims=16,8`` stay overrides). The
members (the product of the axes, in the order given) are trained together: their train states
(params, BatchNorm statistics, optimizer states), their loss weights and their init/dropout keys
are stacked on a leading axis and ``jax.vmap`` runs the very ``loop.train_step`` of a normal run
over them, on one shared data stream: every member sees the same batches. On several devices the
members are spread over a ``sweep`` mesh axis (``vmap(..., spmd_axis_name="sweep")``, stacked
state on ``P("sweep")``) and each member's batch over the ``data`` axis.

Sweepable keys (``SWEEPABLE``): the loss weights, which reach the step as traced scalars, and
``train.seed``, which picks each member's init and dropout keys. ``optim.*`` is not sweepable: the
learning rate is a schedule evaluated inside the step from the config (``inject_hyperparams``
re-computes it each update), so it is a compile-time constant here. A key that changes shapes
(``model.*``) or the data (``data.*``, ``sampler.*``, ``synth.*``, ``train.batch_size``) cannot share
one program and is refused: run one sweep per value.

The data order follows the sweep's ``train.data_seed`` (-1: its base ``train.seed``), not each
member's seed, so every member's ``config.yaml`` records ``train.data_seed`` explicitly: training
that file alone (``python train.py --config <member>/config.yaml``) reproduces the member, up to
the last bits of the vmapped arithmetic (tests/test_sweep.py states the tolerance).

Layout: ``<run_dir>/<name>/sweep.md``, ``sweep.csv`` (every member's validation and test metrics,
the best by validation AOE marked), ``sweep.json``, and ``members/<member>/`` per member, a run
directory exactly as ``train_and_evaluate`` writes one (config.yaml, metrics.jsonl,
params.safetensors, results.json), so ``urbannav tables`` and export read it.

Resuming: there are no intermediate checkpoints. A rerun reports finished members from their
results and trains the unfinished ones (together, from step 0); a sweep interrupted in training
therefore restarts its training, one interrupted while writing keeps the members already written.
A member whose loss turns non-finite is reported as diverged (no params, no results); the others
train on, since nothing couples the members.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import json
import math
import time
import typing
import warnings
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import AxisType, NamedSharding
from jax.sharding import PartitionSpec as P

from urbannav_jax import atomic, config_args, distributed, run_files, tables
from urbannav_jax import config as config_lib
from urbannav_jax.data import pipeline
from urbannav_jax.errors import UserError
from urbannav_jax.evaluation import scoring
from urbannav_jax.evaluation.predictions import policy_predictor
from urbannav_jax.models import policy
from urbannav_jax.training import event_writers, experiment, loop, losses, optim

SWEEPABLE = ("loss.w_reg", "loss.w_ori", "loss.w_arr", "loss.w_hall", "loss.w_heading", "train.seed")
# Prefixes (or keys) that change the shapes of the program or the batches it is fed.
SHAPE_OR_DATA = ("model.", "data.", "sampler.", "synth.", "train.batch_size", "train.data_seed")
MEMBERS_DIR = "members"
TABLE_METRICS = ("AOE", "MAOE", "ADE", "MADE")
BEST_BY = ("val", "AOE")  # lowest exact validation AOE


class SweepError(UserError, ValueError):
    """A sweep grid or config that cannot run as one program."""


class Axis(NamedTuple):
    key: str  # dotted config key, e.g. "loss.w_ori"
    values: tuple  # coerced to the field's type


class Member(NamedTuple):
    name: str  # e.g. "w_ori=5_seed=1": the run directory under members/ and its train.name
    values: dict[str, Any]  # grid key -> value
    cfg: config_lib.Config  # the member's resolved config (what its config.yaml records)


# ----------------------------------------------------------------------------- the grid


def _field_type(key: str) -> Any | None:
    """The declared type of a dotted config key, or None for an unknown key."""
    cls: Any = config_lib.Config
    *parents, leaf = key.split(".")
    for part in parents:
        f = {f.name: f for f in dataclasses.fields(cls)}.get(part)
        if f is None:
            return None
        cls = typing.get_type_hints(cls)[part]
        if not dataclasses.is_dataclass(cls):
            return None
    if not dataclasses.is_dataclass(cls) or leaf not in {f.name for f in dataclasses.fields(cls)}:
        return None
    return typing.get_type_hints(cls)[leaf]


def _not_sweepable(key: str) -> SweepError:
    if key.startswith(SHAPE_OR_DATA):
        return SweepError(f"grid key {key!r} changes the model's shapes or the training data, which one compiled "
                          f"program cannot share: run one sweep (or train.py run) per value of {key}")
    return SweepError(f"grid key {key!r} is not a traced value of the train step (sweepable: {', '.join(SWEEPABLE)}): "
                      f"run one sweep per value of {key}")


def split_grid(tokens: typing.Sequence[str]) -> tuple[list[str], list[Axis]]:
    """(plain overrides, grid axes) from ``key=value`` tokens; a scalar key given ``v1,v2,...`` is an axis.

    Raises ``SweepError`` (one line) for an axis that is not sweepable, a key given twice, or a
    value that does not fit the key's type.
    """
    overrides, axes = [], []
    for text in tokens:
        key, raw = config_lib.parse_override(text)
        tp = _field_type(key)
        is_axis = tp is not None and typing.get_origin(tp) is not tuple and isinstance(raw, str) and "," in raw
        if not is_axis:  # an unknown key fails in load_config, with its did-you-mean
            overrides.append(text)
            continue
        if key not in SWEEPABLE:
            raise _not_sweepable(key)
        if any(a.key == key for a in axes):
            raise SweepError(f"grid key {key!r} is given twice: give all its values in one {key}=v1,v2,...")
        parts = [p.strip() for p in raw.split(",")]
        if any(not p for p in parts):
            raise SweepError(f"grid {text!r}: an empty value; expected {key}=v1,v2,...")
        values = tuple(config_lib.coerce(config_lib.yaml_value(p, f"grid {text!r}"), tp, f"grid {text!r}")
                       for p in parts)
        if len(set(values)) != len(values):
            raise SweepError(f"grid {text!r}: a value is given twice")
        axes.append(Axis(key, values))
    for text in overrides:  # a sweepable key overridden apart from its own axis would be ambiguous
        key = config_lib.parse_override(text)[0]
        if any(a.key == key for a in axes):
            raise SweepError(f"{key} is both a grid axis and an override ({text!r}): give it once")
    return overrides, axes


def _fmt(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def member_name(values: dict[str, Any]) -> str:
    """``{"loss.w_ori": 5.0, "train.seed": 1}`` -> ``"w_ori=5_seed=1"``."""
    return "_".join(f"{k.rsplit('.', 1)[-1]}={_fmt(v)}" for k, v in values.items())


def sweep_path(base: config_lib.Config) -> Path:
    return Path(base.train.run_dir) / base.train.name


def build_members(config_path: Path | None, overrides: list[str],
                  axes: list[Axis]) -> tuple[config_lib.Config, list[Member]]:
    """The base config and every member's resolved config, each validated like a train.py config."""
    base = config_lib.load_config(config_path, overrides)
    if not axes:
        raise SweepError("nothing to sweep: give at least one grid axis, e.g. loss.w_ori=1,5,10 (sweepable: "
                         f"{', '.join(SWEEPABLE)})")
    data_seed = loop.data_seed(base)
    members_dir = sweep_path(base) / MEMBERS_DIR
    members = []
    for combo in itertools.product(*(a.values for a in axes)):
        values = {a.key: v for a, v in zip(axes, combo)}
        name = member_name(values)
        fixed = [f"train.name={name}", f"train.run_dir={members_dir}", f"train.data_seed={data_seed}",
                 "train.controls=[]"]
        cfg = config_lib.load_config(config_path, overrides + [f"{k}={v}" for k, v in values.items()] + fixed)
        members.append(Member(name, values, cfg))
    names = [m.name for m in members]
    if len(set(names)) < len(names):
        clash = next(n for n in names if names.count(n) > 1)
        raise SweepError(f"two members would both be named {clash!r} (values equal to 6 significant digits): "
                         "give grid values that differ in their first 6 digits")
    return base, members


def check_sweep_config(base: config_lib.Config) -> None:
    if (sweep_path(base) / run_files.CONFIG_FILE).is_file():
        raise SweepError(f"{sweep_path(base)} is the run directory of a normal run (it holds "
                         f"{run_files.CONFIG_FILE}): give the sweep its own name, e.g. "
                         f"train.name={base.train.name}_sweep")
    if base.train.stop_after > 0:
        raise SweepError(f"train.stop_after={base.train.stop_after}: a sweep keeps no intermediate checkpoints to "
                         "resume from; run it without train.stop_after")


# ----------------------------------------------------------------------------- the program


def sweep_mesh(num_members: int, batch_size: int):
    """A ("sweep", "data") mesh over every device: the most devices on "sweep" that divide both the
    member count and leave a "data" size that divides the batch."""
    n = jax.device_count()
    distributed.check_batch_size(batch_size, distributed.make_mesh())  # the same error as a normal run
    s = max(d for d in range(1, n + 1) if n % d == 0 and num_members % d == 0 and batch_size % (n // d) == 0)
    return jax.make_mesh((s, n // s), ("sweep", "data"), axis_types=(AxisType.Auto, AxisType.Auto))


def stacked(trees: list):
    """The trees stacked on a new leading axis, on the host: an eager ``jnp.stack`` per leaf would
    compile one concatenation per leaf shape (tens of seconds for the policy's state on XLA:CPU)."""
    return jax.tree.map(lambda *xs: np.stack(xs), *jax.device_get(trees))


def member_slice(tree, i: int):
    return jax.tree.map(lambda x: x[i], tree)


def compile_sweep_step(cfg: config_lib.Config, tx, mesh, states, example, keys, weights):
    """``loop.train_step`` vmapped over (state, key, weights), one shared batch; state and batch donated."""
    members, data_sh = NamedSharding(mesh, P("sweep")), NamedSharding(mesh, P("data"))
    step = functools.partial(loop.train_step, cfg=cfg, tx=tx)

    def sweep_step(states, batch, keys, weights):
        one = lambda s, k, w: step(s, batch, k, weights=w)  # noqa: E731
        return jax.vmap(one, spmd_axis_name="sweep")(states, keys, weights)

    fn = jax.jit(sweep_step, in_shardings=(members, data_sh, members, members),
                 out_shardings=(members, members), donate_argnums=(0, 1))
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Some donated buffers were not usable")
        return fn.lower(states, distributed.to_global(example, data_sh), keys, weights).compile(
            compiler_options=loop.step_compiler_options(cfg))


_member_norms = jax.jit(jax.vmap(loop.update_and_param_norms))  # per member, on logged steps


class _MemberLogs:
    """Stacked step metrics between log boundaries, written per member to its metrics.jsonl."""

    def __init__(self, runs: list, batch_size: int):
        self.runs, self.batch_size = runs, batch_size
        self.pending: list[dict] = []
        self.diverged: dict[int, int] = {}  # member index -> first step with a non-finite metric
        self._t, self._step = time.perf_counter(), 0

    def flush(self, step: int) -> None:
        if not self.pending:
            return
        fetched = jax.device_get(self.pending)  # one read-back per boundary, never per step
        first = step - len(fetched) + 1
        self.pending = []
        now = time.perf_counter()
        rate = (step - self._step) * self.batch_size / max(now - self._t, 1e-9)
        self._t, self._step = now, step
        for i, run in enumerate(self.runs):
            records = [{k: float(v[i]) for k, v in rec.items()} for rec in fetched]
            for j, rec in enumerate(records):
                if i not in self.diverged and not all(math.isfinite(v) for v in rec.values()):
                    self.diverged[i] = first + j
            run.log({"step": step, "split": "train", **loop.window_summary(records), "samples_per_s": rate})


class Trained(NamedTuple):
    variables: list[dict]  # per member: {"params", "batch_stats"} as host arrays
    diverged: dict[int, int]  # member index -> step of its first non-finite metric
    steps: int
    train_goals: int
    num_params: int
    timing: dict[str, float]
    mesh: dict[str, int]  # axis name -> size


def train_members(base: config_lib.Config, members: list[Member], data, *, progress: bool) -> Trained:
    """Train ``members`` together on ``base``'s data stream; their run directories get the train logs."""
    cfg = members[0].cfg  # every member shares all but its weights and seed
    t0 = time.perf_counter()
    mesh = sweep_mesh(len(members), cfg.train.batch_size)
    member_sh, data_sh = NamedSharding(mesh, P("sweep")), NamedSharding(mesh, P("data"))
    local_batch = cfg.train.batch_size // jax.process_count()
    # The same stream as loop.train_and_evaluate builds for any one member's config.
    train_ds = pipeline.train_dataset(
        data.train, cfg.sampler, seed=loop.data_seed(cfg), batch_size=local_batch,
        trajectories=data.train_trajectories, process_index=jax.process_index(),
        process_count=jax.process_count(), num_workers=cfg.data.num_workers,
        **scoring.pixel_kwargs(cfg, data.train), **loop.sampling_kwargs(cfg, data),
    )
    num_goals = pipeline.num_usable_goals(data.train, cfg.sampler, data.train_trajectories)
    steps = loop.total_steps(cfg, num_goals)
    tx = optim.make_optimizer(cfg.optim, steps)
    iterator = iter(train_ds)
    example = pipeline.example_batch(data.train, cfg.sampler, local_batch, **scoring.pixel_kwargs(cfg, data.train))
    t_data = time.perf_counter()
    with loop.one_off_setup():
        states, step_keys = [], []
        for m in members:  # eager init per member: the very params a standalone run starts from
            init_key, step_key = jax.random.split(jax.random.key(m.cfg.train.seed))
            states.append(loop.create_train_state(init_key, example, m.cfg.model, tx))
            step_keys.append(jax.random.key_data(step_key))
        num_params = policy.count_params(states[0].params)
        state = jax.device_put(stacked(states), member_sh)
        keys = jax.device_put(jax.random.wrap_key_data(np.stack(jax.device_get(step_keys))), member_sh)
        weights = {t: jnp.asarray([losses.loss_weights(m.cfg.loss)[t] for m in members], jnp.float32)
                   for t in losses.loss_weights(cfg.loss)}
        weights = jax.device_put(weights, member_sh)
    del states
    t_init = time.perf_counter()
    compiled = compile_sweep_step(cfg, tx, mesh, state, example, keys, weights)
    t_compile = time.perf_counter()

    runs = [run_files.RunDir(loop.run_path(m.cfg)) for m in members]
    for run, m in zip(runs, members, strict=True):  # a member always trains from step 0: a killed
        run.rewind_log(0)                             # attempt's records go
        if distributed.is_primary():
            run.event_writers = event_writers.open_event_writers(m.cfg.train.log_to, run.path, purge_step=1)
    logs = _MemberLogs(runs, cfg.train.batch_size)
    bar = run_files.progress_bar(total=steps, initial=0, enabled=progress, desc=f"{base_name(members)} x{len(members)}")
    try:
        shown = 0
        for step in range(steps):
            done = step + 1
            boundary = done % cfg.train.log_every == 0 or done == steps
            batch = distributed.to_global(next(iterator), data_sh)
            before = loop.snapshot(state.params) if boundary else None
            state, m = compiled(state, batch, keys, weights)
            if before is not None:
                m = {**m, **_member_norms(state.params, before)}
            logs.pending.append(m)
            if boundary:
                logs.flush(done)
                bar.update(done - shown)
                shown = done
        jax.block_until_ready(state)
    finally:
        bar.close()
        for run in runs:
            run.close_event_writers()
    t_train = time.perf_counter()
    host = jax.device_get({"params": state.params, "batch_stats": state.batch_stats})
    variables = [member_slice(host, i) for i in range(len(members))]
    timing = {"setup_s": t_init - t0, "init_s": t_init - t_data, "compile_s": t_compile - t_init,
              "train_s": t_train - t_compile, "step_ms": 1e3 * (t_train - t_compile) / steps}
    return Trained(variables, logs.diverged, steps, num_goals, num_params, timing, dict(mesh.shape))


def base_name(members: list[Member]) -> str:
    return Path(members[0].cfg.train.run_dir).parent.name


def _score_member(member: Member, variables: dict, trained: Trained, data, val_set, mesh) -> dict:
    """Validation and test scores of one member, its params and results written as a normal run writes them."""
    run = run_files.RunDir(loop.run_path(member.cfg))
    results: dict[str, Any] = {"name": member.cfg.train.name, "steps": trained.steps,
                               "train_goals": trained.train_goals, "resumed_from": 0,
                               "num_params": trained.num_params}
    if val_set is not None:
        val = scoring.score_eval_set(policy_predictor(variables, member.cfg, mesh), data.train, val_set, member.cfg)
        if distributed.is_primary():
            run.event_writers = event_writers.open_event_writers(member.cfg.train.log_to, run.path)
        run.log({"step": trained.steps, "split": "val", **scoring.headline(val)})
        run.close_event_writers()
        results["val"] = val
    results["splits"] = scoring.evaluate_variables(variables, member.cfg, mesh, data.eval_stores)
    results["params_sha256"] = run.save_params(variables)
    run.write_results(results)
    return results


# ----------------------------------------------------------------------------- the table


def _metric(results: dict | None, split: str, key: str, mode: str) -> float | None:
    if results is None:
        return None
    scores = results.get("val") if split == "val" else results.get("splits", {}).get(split)
    if not scores or mode not in scores:
        return None
    return scores[mode].get(key)


def best_member(members: list[Member], results: dict[str, dict | None]) -> str | None:
    """The member with the lowest exact validation AOE (None without a validation split)."""
    split, key = BEST_BY
    scored = [(v, m.name) for m in members if (v := _metric(results.get(m.name), split, key, "exact")) is not None
              and math.isfinite(v)]
    return min(scored)[1] if scored else None


def sweep_table(axes: list[Axis], members: list[Member], results: dict[str, dict | None], status: dict[str, str],
                eval_splits: tuple[str, ...], mode: str) -> tables.Table:
    best = best_member(members, results)
    columns = [tables.Column("member", "Member")]
    columns += [tables.Column(a.key, a.key.rsplit(".", 1)[-1]) for a in axes]
    columns += [tables.Column("status", "Status"), tables.Column("best", "Best")]
    splits = ("val", *eval_splits)
    columns += [tables.Column(f"{s}_{k}", k, s) for s in splits for k in TABLE_METRICS]
    rows = []
    for m in members:
        cells: list[tables.Cell] = [m.name, *(_fmt(m.values[a.key]) for a in axes), status[m.name],
                                    "best" if m.name == best else ""]
        for s in splits:
            # validation is scored exactly (as every run's validation log is); the test splits in eval.mode
            cells += [_metric(results.get(m.name), s, k, "exact" if s == "val" else mode) for k in TABLE_METRICS]
        rows.append(tuple(cells))
    caption = "Validation: exact metrics" + (f"; {', '.join(eval_splits)}: {mode} metrics" if eval_splits else "")
    caption += ". Best: lowest exact validation AOE."
    return tables.Table(tuple(columns), tuple(rows), caption=caption)


def write_outputs(path: Path, table: tables.Table, summary: dict) -> list[Path]:
    path.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in (("sweep.md", tables.to_markdown(table)), ("sweep.csv", tables.to_csv(table)),
                       ("sweep.json", json.dumps(summary, indent=2, allow_nan=True))):
        atomic.write_text(path / name, text)
        written.append(path / name)
    return written


# ----------------------------------------------------------------------------- the command


def run_sweep(config_path: Path | None, tokens: typing.Sequence[str], *, progress: bool | None = None) -> dict:
    """Parse, check, train the unfinished members together, score every member, write the table."""
    overrides, axes = split_grid(tokens)
    base, members = build_members(config_path, overrides, axes)
    check_sweep_config(base)
    event_writers.check_log_to(base.train.log_to)
    if jax.process_count() > 1:
        raise SweepError("urbannav sweep runs in one process (its members share one host's data stream); "
                         f"this job has {jax.process_count()} processes")
    for m in members:  # a member directory holding another config stops the sweep before any work
        loop.check_run_dir(m.cfg)
    if base.train.checkpoint_every or base.train.eval_every:
        print("sweep: train.checkpoint_every and train.eval_every are not used (members are validated once, "
              "at the end; no intermediate checkpoints)", flush=True)
    t0 = time.perf_counter()
    results: dict[str, dict | None] = {}
    status: dict[str, str] = {}
    todo = []
    for m in members:
        run = run_files.RunDir(loop.run_path(m.cfg))
        if run.finished:
            results[m.name] = loop._finished_results(run, m.cfg)
            status[m.name] = "finished before"
        else:
            todo.append(m)
    timing: dict[str, float] = {}
    mesh_shape: dict[str, int] = {}
    if todo:
        experiment.ensure_data(base)
        data = loop.open_datasets(todo[0].cfg)
        for m in todo:
            run_files.RunDir(loop.run_path(m.cfg)).write_config(m.cfg)  # accepted: record what runs
        show = base.train.progress if progress is None else progress
        print(f"sweep {base.train.name}: training {len(todo)} member(s) in one program"
              + (f" ({len(members) - len(todo)} finished before)" if len(todo) < len(members) else ""), flush=True)
        trained = train_members(base, todo, data, progress=show)
        timing, mesh_shape = dict(trained.timing), trained.mesh
        t_eval = time.perf_counter()
        val_set = pipeline.build_eval_set(data.train, base.sampler, seed=base.data.eval_seed,
                                          trajectories=data.val_trajectories) if len(data.val_trajectories) else None
        mesh = distributed.make_mesh()
        for i, m in enumerate(todo):
            if i in trained.diverged:
                results[m.name], status[m.name] = None, f"diverged at step {trained.diverged[i]}"
                continue
            results[m.name] = _score_member(m, trained.variables[i], trained, data, val_set, mesh)
            status[m.name] = "trained"
        timing["eval_s"] = time.perf_counter() - t_eval
    timing["wall_s"] = time.perf_counter() - t0
    table = sweep_table(axes, members, results, status, base.data.eval_splits, base.eval.mode)
    best = best_member(members, results)
    summary = {
        "name": base.train.name,
        "grid": {a.key: list(a.values) for a in axes},
        "best": best, "best_by": f"lowest exact {BEST_BY[0]} {BEST_BY[1]}",
        "members": {m.name: {"values": m.values, "status": status[m.name],
                             "run": str(loop.run_path(m.cfg))} for m in members},
        "timing": timing, "devices": jax.device_count(), "mesh": mesh_shape,
    }
    written = write_outputs(sweep_path(base), table, summary)
    print()
    print(tables.to_markdown(table))
    print(f"best by exact validation AOE: {best}" if best else "no member has a validation score (none marked best)")
    print("wrote " + ", ".join(str(p) for p in written), flush=True)
    return {**summary, "results": results}


def main(argv: list[str] | None = None) -> None:
    parser = config_args.parser("urbannav sweep", __doc__.split("\n\n")[0])
    args = parser.parse_intermixed_args(argv)
    if args.help:
        parser.print_help()
        print(f"\ngrid: key=v1,v2,... for a key among {', '.join(SWEEPABLE)}; every combination trains in one "
              "program.\nconfig keys:")
        print(config_lib.help_text(config_args.load(args, overrides=False)))
        return None
    path = config_args.config_path(args)
    run_sweep(path, args.overrides)
