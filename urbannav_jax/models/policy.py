"""The UrbanNav policy (docs/REFERENCE.md, "Architecture"): one Linen module, every variant chosen by ``ModelConfig``.

Functional boundary: ``init(rng, batch, cfg) -> variables`` and
``apply(variables, batch, cfg, *, train, rng) -> Outputs``. ``variables`` is a plain nested
dict ``{"params": ..., "batch_stats": ...}``, so it stacks under ``vmap``, shards under ``jit``,
exports and checkpoints as it is. The module is rebuilt from (cfg, dims) on every call;
that is free, and it keeps no state outside ``variables``.

Token layouts (A = attn_dim; C = context; every token has width A):

- ``film`` (the paper's model): ``[FiLM(current obs | text), C-1 earlier obs, text]``, then
  the per-token fusion MLP. The authors' code runs FiLM on the current image; here it runs on
  the current frame's cached feature (``layers.FiLM``). ``film=False`` keeps the projected
  current obs unmodulated. With A == D_v the earlier obs enter raw, as in the authors' code;
  otherwise through ``vision_compress``.
- ``film_image`` (the authors' UrbanNavFiLM as published): their FiLM CNN over the current
  frame's pixels (``film_image.FiLMNetwork``), flattened and ``obsgoal_compress``-ed to D_v,
  then ``[that, C-1 earlier obs raw, text]`` through the fusion MLP, exactly as their forward.
  Their ``vision_compress``, ``coord_compress`` and ``sa_layer`` template are never called
  there, so they hold no parameters here. Where this project's options go beyond theirs, its
  conventions hold: with A != D_v the C obs-like tokens (the CNN's and the earlier obs) go
  through ``vision_compress``; ``pose_token`` appends the pose token; ``orientation_head``
  adds the heading head (the authors have none: set it false to get their model exactly);
  ``film=False`` runs the CNN's residual blocks unmodulated.
- ``mlp`` (the authors' UrbanNavMLP): ``[text, C obs]`` through the fusion MLP.
- ``cross_attention`` (the authors' UrbanNavCrossAttention): the text, broadcast to C query
  slots, attends to the C projected obs in ``num_layers`` cross-attention layers; no fusion
  MLP. As in the code the C slots hold the same query, so without dropout they carry the
  same text-conditioned summary of the obs and differ only by their positions downstream.
  The authors' loop feeds every layer the original inputs, so only its last layer reaches
  the output; the layers are chained here, as the loop's shape intends, unless
  ``cross_attention_chained=False`` (an imported authors' checkpoint runs as theirs did).

Then the past-pose token (polar embedding of the C past poses -> Linear -> A) is appended
(always for ``mlp``, with ``pose_token`` otherwise), the sinusoidal positions are added, a
pre-norm Transformer encoder runs, an MLP decodes the flattened tokens, and linear heads read
waypoints, the arrival logit and (optionally) unit motion headings. Hallucinated features
are output tokens ``1..P`` (``0..P-1`` for cross_attention, whose obs slots start at 0; the
authors' slice there yields C-1 tokens for P targets), through a Linear A -> D_v when A != D_v.
"""

from __future__ import annotations

import math
from typing import Any

import flax.errors
import flax.linen as nn
import jax
import jax.numpy as jnp

from urbannav_jax.config import ModelConfig
from urbannav_jax.models import film_image, layers, registry
from urbannav_jax.models.outputs import Outputs

ORIENTATION_EPS = 1e-6
MISSING_IMAGE = ("Batch.image: model.fusion='film_image' reads the current frame's pixels (B, S, S, 3) uint8, "
                 "got None (ask the pipeline for them: with_image=True)")


def _compute_dtype(cfg: ModelConfig) -> Any:
    if cfg.dtype == "float32":
        return jnp.float32
    if cfg.dtype == "bfloat16":
        return jnp.bfloat16
    raise ValueError(f"model.dtype: expected 'float32' or 'bfloat16', got {cfg.dtype!r}")


FUSIONS = ("film", "film_image", "mlp", "cross_attention")


def uses_pose_token(cfg: ModelConfig) -> bool:
    return cfg.fusion == "mlp" or cfg.pose_token


def reads_pixels(cfg: ModelConfig) -> bool:
    """True for the variant that reads ``Batch.image`` (the pipeline must be asked for pixels)."""
    return cfg.fusion == "film_image" and cfg.policy == "urbannav"


class UrbanNavPolicy(nn.Module):
    """Features in, waypoints out. Inputs: obs (B, C, D_v), text (B, D_t), past (B, C, 2) and,
    for film_image only, image (B, S, S, 3) uint8."""

    cfg: ModelConfig
    d_v: int
    d_t: int
    context: int
    pred: int

    @nn.compact
    def __call__(self, obs_BxCxDv: jax.Array, text_BxDt: jax.Array, past_BxCx2: jax.Array,
                 image_BxSxSx3: jax.Array | None = None, *,
                 train: bool) -> tuple[jax.Array, jax.Array | None, jax.Array, jax.Array | None]:
        """-> (waypoints (B,P,2), orientation (B,P,2) | None, arrival_logit (B,), features (B,P,D_v) | None)."""
        self._check_dims(obs_BxCxDv, text_BxDt, past_BxCx2)
        cfg, dtype = self.cfg, self._dtype()
        obs, text = obs_BxCxDv.astype(dtype), text_BxDt.astype(dtype)  # features arrive as float16
        goal_input = None  # what the goal head reads (model.goal_head)
        if cfg.fusion == "film":
            tokens, feature_start, goal_input = self._film_tokens(obs, text, train)
        elif cfg.fusion == "film_image":
            tokens, feature_start = self._film_image_tokens(obs, text, image_BxSxSx3, train)
        elif cfg.fusion == "mlp":
            tokens, feature_start = self._mlp_tokens(obs, text, train)
        elif cfg.fusion == "cross_attention":
            tokens, feature_start = self._cross_attention_tokens(obs, text, train)
        else:
            raise ValueError(f"model.fusion: expected one of {', '.join(FUSIONS)}, got {cfg.fusion!r}")
        if uses_pose_token(cfg):
            tokens = jnp.concatenate([tokens, self._pose_token(past_BxCx2)[:, None]], axis=1)

        b, length, a = tokens.shape
        tokens = tokens + jnp.asarray(layers.sinusoidal_positions(length, a), dtype)[None]
        out_BxLxA = layers.TransformerEncoder(cfg.num_layers, cfg.num_heads, cfg.ff_factor, cfg.dropout,
                                              dtype, name="encoder")(tokens, deterministic=not train)
        if not cfg.decoder_dims:
            raise ValueError("model.decoder_dims: expected at least one width, got ()")
        z = layers.MLPDecoder(tuple(cfg.decoder_dims), dtype, name="decoder")(out_BxLxA.reshape(b, length * a))
        waypoints, orientation, arrival, extras = self._heads(z)
        outs = (waypoints, orientation, arrival, self._hallucinate(out_BxLxA, feature_start))
        if cfg.goal_head:
            # film: the head reads the FiLM-modulated current frame alone, before the past poses and
            # the earlier frames join; from there the goal's side is found only by matching the
            # text to what the frame shows (from the decoder output it is read off the path ahead)
            head_in = z if goal_input is None else goal_input
            extras["goal"] = layers.Linear(2, dtype=dtype, name="goal_head")(head_in).astype(jnp.float32)
        # a fifth output, {name: array} of the optional heads, only when one is on: the four-output
        # contract stays as it was
        return outs + (extras,) if extras else outs

    def _check_dims(self, obs: jax.Array, text: jax.Array, past: jax.Array) -> None:
        expected = {"obs": (self.context, self.d_v), "text": (self.d_t,), "past": (self.context, 2)}
        for name, arr in (("obs", obs), ("text", text), ("past", past)):
            if tuple(arr.shape[1:]) != expected[name]:
                dims = ", ".join(map(str, expected[name]))
                raise ValueError(f"Batch.{name}: the policy was built for (B, {dims}), got shape {tuple(arr.shape)}")

    def _heads(self, z_BxZ: jax.Array) -> tuple[jax.Array, jax.Array | None, jax.Array, dict]:
        """Linear heads on the decoder output: waypoints, unit headings (or None), arrival logit,
        and with ``waypoint_modes`` > 1 {"modes", "mode_logits"}."""
        b, dtype, k = z_BxZ.shape[0], self._dtype(), self.cfg.waypoint_modes
        waypoints = layers.Linear(k * self.pred * 2, dtype=dtype, name="waypoint_head")(z_BxZ)
        waypoints = waypoints.astype(jnp.float32).reshape(b, k, self.pred, 2)
        extras = {}
        if k > 1:
            logits = layers.Linear(k, dtype=dtype, name="mode_head")(z_BxZ).astype(jnp.float32)
            extras = {"modes": waypoints, "mode_logits": logits}
            best = jnp.argmax(logits, axis=-1)
            waypoints = jnp.take_along_axis(waypoints, best[:, None, None, None], axis=1)
        arrival = layers.Linear(1, dtype=dtype, name="arrival_head")(z_BxZ)
        orientation = None
        if self.cfg.orientation_head:
            v = layers.Linear(self.pred * 2, dtype=dtype, name="orientation_head")(z_BxZ)
            v = v.astype(jnp.float32).reshape(b, self.pred, 2)
            orientation = v * jax.lax.rsqrt(jnp.sum(v * v, axis=-1, keepdims=True) + ORIENTATION_EPS ** 2)
        return waypoints[:, 0], orientation, arrival.astype(jnp.float32)[:, 0], extras

    def _hallucinate(self, out_BxLxA: jax.Array, start: int) -> jax.Array | None:
        """Output tokens start..start+P-1 as the next P frames' features (B, P, D_v), or None."""
        if not self.cfg.hallucination:
            return None
        length, a = out_BxLxA.shape[1:]
        if start + self.pred > length:
            raise ValueError(f"model.fusion={self.cfg.fusion!r} has {length} tokens; hallucinating "
                             f"{self.pred} frames from token {start} needs pred <= context")
        features = out_BxLxA[:, start:start + self.pred]
        if a != self.d_v:
            features = layers.Linear(self.d_v, dtype=self._dtype(), name="feature_proj")(features)
        return features.astype(jnp.float32)

    # --------------------------------------------------------------------- token builders

    def _dtype(self) -> Any:
        return _compute_dtype(self.cfg)

    def _text_token(self, text_BxDt: jax.Array, train: bool) -> jax.Array:
        """The authors' text_compress: Linear(D_t, A) + norm over the batch -> (B, A)."""
        h = layers.Linear(self.cfg.attn_dim, dtype=self._dtype(), name="text_compress")(text_BxDt)
        return layers.feature_norm(self.cfg.fusion_norm, h, train=train, name="text_compress_norm",
                                   dtype=self._dtype())

    def _vision_compress(self, obs: jax.Array) -> jax.Array:
        return layers.Linear(self.cfg.attn_dim, dtype=self._dtype(), name="vision_compress")(obs)

    def _fuse(self, tokens_BxLxA: jax.Array, train: bool) -> jax.Array:
        return layers.FusionMLP(self.cfg.ff_factor, self.cfg.fusion_norm, self._dtype(), name="fusion")(
            tokens_BxLxA, train=train)

    def _pose_token(self, past_BxCx2: jax.Array) -> jax.Array:
        """The authors' coord token: flattened polar embedding of the C past poses -> (B, A)."""
        enc = layers.polar_embedding(past_BxCx2, self.cfg.num_freqs)
        enc = enc.reshape(enc.shape[0], -1)  # pose-major, as torch's .view(B, -1)
        return layers.Linear(self.cfg.attn_dim, dtype=self._dtype(), name="coord_compress")(enc)

    def _film_tokens(self, obs: jax.Array, text: jax.Array, train: bool) -> tuple[jax.Array, int, jax.Array]:
        cfg = self.cfg
        proj = layers.Linear(cfg.attn_dim, dtype=self._dtype(), name="current_proj")
        if cfg.film_context:  # every frame through the current frame's projection and FiLM blocks
            frames = layers.FiLM(cfg.film_blocks, self._dtype(), name="film")(proj(obs), text)
            current, earlier = frames[:, -1], frames[:, :-1]
        else:
            current = proj(obs[:, -1])
            if cfg.film:
                current = layers.FiLM(cfg.film_blocks, self._dtype(), name="film")(current, text)
            earlier = obs[:, :-1]
            if cfg.attn_dim != self.d_v:
                earlier = self._vision_compress(earlier)
        tokens = jnp.concatenate([current[:, None], earlier, self._text_token(text, train)[:, None]], axis=1)
        return self._fuse(tokens, train), 1, current

    def _film_image_tokens(self, obs: jax.Array, text: jax.Array, image: jax.Array | None,
                           train: bool) -> tuple[jax.Array, int]:
        cfg = self.cfg
        if image is None:
            raise ValueError(MISSING_IMAGE)
        pixels = film_image.normalise_pixels(image, cfg.image_size)
        feat_BxF = film_image.FiLMNetwork(cfg.image_channels, cfg.image_blocks, tuple(cfg.image_widths),
                                          film=cfg.film, dtype=self._dtype(), name="obsgoal_encoder")(pixels, text)
        current = layers.Linear(self.d_v, dtype=self._dtype(), name="obsgoal_compress")(feat_BxF)
        visual_BxCxDv = jnp.concatenate([current[:, None], obs[:, :-1]], axis=1)
        if cfg.attn_dim != self.d_v:
            visual_BxCxDv = self._vision_compress(visual_BxCxDv)
        tokens = jnp.concatenate([visual_BxCxDv, self._text_token(text, train)[:, None]], axis=1)
        return self._fuse(tokens, train), 1

    def _mlp_tokens(self, obs: jax.Array, text: jax.Array, train: bool) -> tuple[jax.Array, int]:
        tokens = jnp.concatenate([self._text_token(text, train)[:, None], self._vision_compress(obs)], axis=1)
        return self._fuse(tokens, train), 1

    def _cross_attention_tokens(self, obs: jax.Array, text: jax.Array, train: bool) -> tuple[jax.Array, int]:
        cfg = self.cfg
        keys_BxCxA = self._vision_compress(obs)
        text_BxCxA = jnp.broadcast_to(self._text_token(text, train)[:, None], keys_BxCxA.shape)
        queries_BxCxA = out_BxCxA = text_BxCxA
        for i in range(cfg.num_layers):
            out_BxCxA = layers.MultiHeadAttention(cfg.num_heads, cfg.dropout, self._dtype(),
                                                  name=f"cross_attention_{i}")(
                queries_BxCxA, keys_BxCxA, deterministic=not train)
            queries_BxCxA = out_BxCxA if cfg.cross_attention_chained else text_BxCxA
        return out_BxCxA, 0


# ----------------------------------------------------------------------------- functional API


def make_module(cfg: ModelConfig, d_v: int, d_t: int, context: int, pred: int) -> UrbanNavPolicy:
    return UrbanNavPolicy(cfg, d_v=d_v, d_t=d_t, context=context, pred=pred)


def _check_inputs(obs: Any, text: Any, past: Any, image: Any = None, cfg: ModelConfig | None = None) -> None:
    """Rank and batch checks that name the Batch field (dims are checked by the module)."""
    for name, arr, rank, layout in (("obs", obs, 3, "(B, C, D_v)"), ("text", text, 2, "(B, D_t)"),
                                    ("past", past, 3, "(B, C, 2)")):
        if arr.ndim != rank:
            raise ValueError(f"Batch.{name}: expected {layout}, got shape {tuple(arr.shape)}")
    if past.shape[-1] != 2 or past.shape[1] != obs.shape[1]:
        raise ValueError(f"Batch.past: expected (B, C={obs.shape[1]}, 2), got shape {tuple(past.shape)}")
    if not obs.shape[0] == text.shape[0] == past.shape[0]:
        raise ValueError(f"Batch: obs, text and past disagree on B: {obs.shape[0]}, {text.shape[0]}, {past.shape[0]}")
    if cfg is not None and reads_pixels(cfg):
        if image is None:
            raise ValueError(MISSING_IMAGE)
        if image.ndim != 4 or image.shape[0] != obs.shape[0] or image.shape[-1] != 3:
            raise ValueError(f"Batch.image: expected (B={obs.shape[0]}, S, S, 3) uint8, got shape {tuple(image.shape)}")


def init(rng: jax.Array, example_batch: Any, cfg: ModelConfig) -> dict[str, Any]:
    """Fresh variables ``{"params", "batch_stats"}``; dims from the batch (obs, text, past, waypoints).

    Only the batch's shapes are read (arrays or ``jax.ShapeDtypeStruct``), so
    ``jax.eval_shape(lambda k: init(k, batch, cfg), key)`` sizes a model without allocating it.
    ``batch_stats`` is ``{}`` when the model has no BatchNorm.
    """
    shape = lambda name: tuple(getattr(example_batch, name).shape)  # noqa: E731
    obs, text, past = (jnp.zeros(shape(name), jnp.float32) for name in ("obs", "text", "past"))
    image = None
    if reads_pixels(cfg) and getattr(example_batch, "image", None) is not None:
        image = jnp.zeros(shape("image"), jnp.uint8)
    _check_inputs(obs, text, past, image, cfg)
    if len(shape("waypoints")) != 3 or shape("waypoints")[-1] != 2:
        raise ValueError(f"Batch.waypoints: expected (B, P, 2), got shape {shape('waypoints')}")
    if cfg.policy != "urbannav":  # another family (the paper's baselines register in models/baselines.py)
        return registry.family(cfg.policy).init(rng, obs, text, shape("waypoints")[1], cfg)
    module = make_module(cfg, d_v=obs.shape[-1], d_t=text.shape[-1], context=obs.shape[1],
                         pred=shape("waypoints")[1])
    # Eager on purpose: XLA takes seconds to compile the threefry draws of a jitted init, while
    # eager draws compile once per shape and are reused by every later init.
    variables = module.init(rng, obs, text, past, image, train=False)
    return {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}


def apply(variables: dict[str, Any], batch: Any, cfg: ModelConfig, *, train: bool,
          rng: jax.Array | None = None) -> Outputs:
    """Run the policy on ``batch.obs``, ``batch.text``, ``batch.past`` and, for film_image,
    ``batch.image`` (targets are not read, but by nomad_clip in train mode: its diffusion targets)."""
    if cfg.policy != "urbannav":
        _check_inputs(batch.obs, batch.text, batch.past)
        return registry.family(cfg.policy).forward(variables, batch.obs, batch.text, cfg, train=train, rng=rng,
                                                   waypoints=batch.waypoints)
    return forward(variables, batch.obs, batch.text, batch.past, cfg, train=train, rng=rng,
                   image=getattr(batch, "image", None))


def forward(variables: dict[str, Any], obs_BxCxDv: jax.Array, text_BxDt: jax.Array, past_BxCx2: jax.Array,
            cfg: ModelConfig, *, train: bool, rng: jax.Array | None = None,
            image: jax.Array | None = None) -> Outputs:
    """``apply`` on bare arrays (the export boundary). ``rng`` feeds dropout when training;
    ``image`` (B, S, S, 3) uint8 is read by film_image only."""
    _check_inputs(obs_BxCxDv, text_BxDt, past_BxCx2, image, cfg)
    if cfg.policy != "urbannav":
        return registry.family(cfg.policy).forward(variables, obs_BxCxDv, text_BxDt, cfg, train=train, rng=rng)
    if not reads_pixels(cfg):
        image = None
    params = variables["params"]
    pred = params["waypoint_head"]["kernel"].shape[-1] // (2 * cfg.waypoint_modes)
    module = make_module(cfg, d_v=obs_BxCxDv.shape[-1], d_t=text_BxDt.shape[-1], context=obs_BxCxDv.shape[1],
                         pred=pred)
    batch_stats = variables.get("batch_stats", {})
    rngs = {}
    if train and cfg.dropout > 0:
        if rng is None:
            raise ValueError(f"model.dropout={cfg.dropout} needs an rng when train=True")
        rngs["dropout"] = rng
    bn_train = train and cfg.fusion_norm == "batch"
    if bn_train and obs_BxCxDv.shape[0] < 2:
        raise ValueError("BatchNorm training needs a batch of at least 2 (the text token's statistics "
                         "are over the batch); use model.fusion_norm='layer' for batch size 1")
    try:
        if bn_train:
            outs, updates = module.apply({"params": params, "batch_stats": batch_stats}, obs_BxCxDv, text_BxDt,
                                         past_BxCx2, image, train=True, rngs=rngs, mutable=["batch_stats"])
            batch_stats = updates["batch_stats"]
        else:
            outs = module.apply({"params": params, "batch_stats": batch_stats}, obs_BxCxDv, text_BxDt,
                                past_BxCx2, image, train=train, rngs=rngs)
    except (flax.errors.ScopeParamShapeError, flax.errors.ScopeParamNotFoundError) as e:
        raise ValueError(f"these variables do not fit the batch or model config (obs {tuple(obs_BxCxDv.shape)}, "
                         f"text {tuple(text_BxDt.shape)}, fusion={cfg.fusion!r}): {e}") from None
    extras = outs[4] if len(outs) > 4 else {}
    return Outputs(*outs[:4], batch_stats=batch_stats, goal=extras.get("goal"), modes=extras.get("modes"),
                   mode_logits=extras.get("mode_logits"))


def count_params(params: Any) -> int:
    """Trainable parameter count; works on arrays and on ``jax.eval_shape`` structs."""
    return sum(math.prod(x.shape) for x in jax.tree.leaves(params))
