"""Predictors and the predictions they make on an evaluation set.

A predictor maps a host ``Batch`` to ``PredictorOutput``. The policy predictor places the
variables on the device once and sends only the model's inputs (``ModelInputs``) per batch:
targets stay on the host, where scoring reads them.

In a multi-process job each process builds only its rows of every global batch, the policy
runs on every device and gives each process its rows back, and ``collect_predictions(gather=True)``
gathers the rows of all processes (predictions, targets, weights, indices), so every process ends
up with the same ``Predictions`` and scores the same table.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from urbannav_jax import distributed
from urbannav_jax.config import Config, ModelConfig
from urbannav_jax.data.batch import Batch
from urbannav_jax.models import policy


class ModelInputs(NamedTuple):
    """What the policy reads: obs (B,T,D_v), text (B,D_t), past (B,T,2), image (B,S,S,3) uint8 or None."""

    obs: Any
    text: Any
    past: Any
    image: Any = None

    @classmethod
    def from_batch(cls, batch: Batch) -> ModelInputs:
        return cls(batch.obs, batch.text, batch.past, getattr(batch, "image", None))


class PredictorOutput(NamedTuple):
    waypoints: Any  # (B, H, 2) step units
    arrival_logit: Any = None  # (B,) or None for predictors without an arrival head


class Predictions(NamedTuple):
    """The real rows of an evaluation set, in eval-set order (sorted by ``index``)."""

    waypoints: np.ndarray  # (N, H, 2) predicted, step units
    gt: np.ndarray  # (N, H, 2)
    arrival_logit: np.ndarray | None  # (N,)
    arrived: np.ndarray  # (N,)
    step_scale: np.ndarray  # (N,) metres per step unit
    index: np.ndarray  # (N,) eval-tuple index


Predictor = Callable[[Batch], PredictorOutput]


def predict(variables: dict, inputs: ModelInputs, *, model_cfg: ModelConfig, text_blind: bool) -> PredictorOutput:
    text = jnp.zeros_like(inputs.text) if text_blind else inputs.text  # the text-blind control
    image = {} if inputs.image is None else {"image": inputs.image}
    out = policy.forward(variables, inputs.obs, text, inputs.past, model_cfg, train=False, **image)
    return PredictorOutput(out.waypoints, out.arrival_logit)


@functools.cache
def _jitted_predict(model_cfg: ModelConfig, text_blind: bool, mesh) -> Callable:
    # One compilation per (model config, mesh): periodic validation and every split reuse it.
    return jax.jit(
        functools.partial(predict, model_cfg=model_cfg, text_blind=text_blind),
        in_shardings=(distributed.replicated(mesh), distributed.batch_sharded(mesh)),
        out_shardings=distributed.replicated(mesh),
    )


def policy_predictor(variables: dict, cfg: Config, mesh, *, text_blind: bool | None = None) -> Predictor:
    """The policy as a predictor; ``text_blind`` defaults to the run's ``train.text_blind``."""
    blind = cfg.train.text_blind if text_blind is None else text_blind
    fn = _jitted_predict(cfg.model, blind, mesh)
    on_device = jax.device_put(variables, distributed.replicated(mesh))
    data_sharding = distributed.batch_sharded(mesh)
    if jax.process_count() == 1:
        return lambda batch: fn(on_device, distributed.to_global(ModelInputs.from_batch(batch), data_sharding))

    def this_process_rows(batch: Batch) -> PredictorOutput:  # several processes: each gets its own rows back
        inputs = distributed.to_global(ModelInputs.from_batch(batch), data_sharding)
        out = fn(on_device, inputs)  # replicated: every row on every process
        rows = distributed.process_rows(inputs.obs)
        return PredictorOutput(*(None if x is None else np.asarray(jax.device_get(x))[rows] for x in out))

    return this_process_rows


class _HostRows(NamedTuple):
    """The host side of an evaluation batch that scoring reads."""

    gt: np.ndarray
    arrived: np.ndarray
    step_scale: np.ndarray
    index: np.ndarray
    weight: np.ndarray


def collect_predictions(predictor: Predictor, batches: Iterator[Batch], *, gather: bool = False) -> Predictions:
    """Run a predictor over padded evaluation batches; keep the real rows, in eval-set order.

    ``gather``: the batches are this process's rows of a multi-process evaluation; every
    process's rows are gathered (a collective: every process calls it with as many batches).
    """
    parts: dict[str, list] = {k: [] for k in Predictions._fields}
    has_logit = True
    for batch in batches:
        out = PredictorOutput(*jax.device_get(tuple(predictor(batch))))
        host = _HostRows(*(np.asarray(x) for x in (batch.waypoints, batch.arrived, batch.step_scale,
                                                    batch.index, batch.weight)))
        if gather:
            host, out = distributed.gather_rows((host, out))
        keep = host.weight > 0
        parts["waypoints"].append(np.asarray(out.waypoints)[keep])
        parts["gt"].append(host.gt[keep])
        parts["arrived"].append(host.arrived[keep])
        parts["step_scale"].append(host.step_scale[keep])
        parts["index"].append(host.index[keep])
        if out.arrival_logit is None:
            has_logit = False
        else:
            parts["arrival_logit"].append(np.asarray(out.arrival_logit)[keep])
    if not parts["index"]:
        raise ValueError("collect_predictions: the evaluation set yielded no batches")
    joined = {k: np.concatenate(v) if v else None for k, v in parts.items()}
    if not has_logit:
        joined["arrival_logit"] = None
    order = np.argsort(joined["index"], kind="stable")  # eval-set order, whatever the batching
    return Predictions(**{k: None if v is None else v[order] for k, v in joined.items()})
