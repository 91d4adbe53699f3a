"""Orbax checkpoints that hold the train state AND the Grain iterator state.

Restoring both gives an exact resume: the same batches in the same order, and (because step
randomness is ``fold_in(key, step)``) the same dropout masks, so a resumed run's final params
are bit-identical to an uninterrupted one. Saves are asynchronous; ``close`` waits for them, so
a run never exits with a half-written checkpoint.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import grain
import jax
import orbax.checkpoint as ocp

from urbannav_jax import config as config_lib


# Keys that change how a run is watched, paced or scored, not what it trains: a resume may change them.
RESUMABLE_KEYS = {"train.progress", "train.stop_after", "train.checkpoint_every", "train.eval_every",
                  "train.log_every", "train.controls", "data.num_workers", "data.eval_splits", "data.eval_seed"}
RESUMABLE_SECTIONS = ("eval.",)


class CheckpointMismatchError(RuntimeError):
    pass


def config_changes(saved: dict, cfg: config_lib.Config) -> list[str]:
    """Dotted keys whose value differs between a saved config dict and ``cfg``."""
    now = {k: v for k, v, _ in config_lib.flat_items(cfg)}
    before = {k: v for k, v, _ in config_lib.flat_items(config_lib.from_dict(saved, "checkpoint"))}
    return sorted(k for k in now if k not in RESUMABLE_KEYS and not k.startswith(RESUMABLE_SECTIONS)
                  and now[k] != before.get(k))


class Checkpointer:
    def __init__(self, directory: Path, max_to_keep: int = 2):
        self.directory = Path(directory).absolute()
        self._mngr = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
        )

    def save(self, step: int, state: Any, iterator, cfg: config_lib.Config) -> None:
        if self._mngr.latest_step() == step:
            return
        self._mngr.save(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state),
                data=grain.checkpoint.CheckpointSave(iterator),
                meta=ocp.args.JsonSave({"step": step, "config": config_lib.to_dict(cfg)}),
            ),
        )

    def restore_latest(self, state: Any, iterator, cfg: config_lib.Config):
        """(state, iterator) from the latest checkpoint, or the inputs unchanged if none.

        A checkpoint written under another config is an error, not a silent mix of two runs.
        """
        step = self._mngr.latest_step()
        if step is None:
            return state, iterator
        saved = self._mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        changed = config_changes(saved["config"], cfg)
        if changed:
            raise CheckpointMismatchError(
                f"{self.directory}: the checkpoint at step {step} was written by a run with another config "
                f"(differs in {', '.join(changed)}). Use a new train.name, or delete {self.directory.parent} "
                "to start over."
            )
        abstract = jax.tree.map(
            lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=getattr(a, "sharding", None)), state
        )
        restored = self._mngr.restore(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract),
                data=grain.checkpoint.CheckpointRestore(iterator),
            ),
        )
        return type(state)(*restored["state"]) if isinstance(state, tuple) else restored["state"], restored["data"]

    def latest_step(self) -> int | None:
        return self._mngr.latest_step()

    def close(self) -> None:
        self._mngr.wait_until_finished()
        self._mngr.close()
