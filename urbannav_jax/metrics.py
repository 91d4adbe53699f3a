"""Offline trajectory metrics (docs/REFERENCE.md, "Metrics"). NumPy and the standard library only.

Two evaluator modes:

``exact`` (default)
    Per-sample averaging over every sample (optionally weighted, so padded rows of a ragged last
    batch count zero), float64, the angle of a cosine that cannot leave [-1, 1] (computed as
    ``atan2(|u x v|, u . v)`` of the unit vectors: arccos of the clamped cosine, minus arccos's
    rounding error near 0 and 180 degrees), and a defined zero case:
    both vectors zero -> 0 degrees (standing still, predicted exactly); exactly one zero -> 90
    degrees (the direction is undefined and scores as orthogonal, the value the official code
    also gives, so the two modes agree there).

``official``
    The authors' ``test_epoch`` (CASIA-IVA-Lab/UrbanNav ``utils/urbannav_trainer.py``), quirks
    included, for comparison with published numbers: float32 like torch; consecutive batches of
    ``batch_size`` with drop_last; every metric is a per-batch mean, then ``np.nanmean`` over
    batches, key by key (equal to torch up to float32 summation order, not bit for bit).
    The cosine is ``torch.nn.functional.cosine_similarity`` as of PyTorch 2.x,
    ``sum(x / max(||x||, eps) * y / max(||y||, eps))`` with eps = 1e-8, not clamped: a float32
    rounding excursion past 1 (e.g. identical vectors (0.3, 0.3)) makes ``arccos`` NaN, which
    turns that batch's angle metrics and WF NaN, and nanmean drops the batch for those keys.
    A zero vector has cosine 0, so it scores 90 degrees, even when both are zero.

Non-finite predictions: exact mode refuses NaN/inf waypoints or a NaN arrival logit with an
error that says how many rows (``nonfinite="drop"`` drops them and reports ``nonfinite_dropped``);
official mode keeps the authors' behaviour, a NaN batch that ``nanmean`` drops, and reports how
many batches it dropped as ``nan_batches_dropped``. A NaN logit never counts as a correct arrival
(torch would count it right against label 0). Complex input is refused.

Keys: AOE, MAOE (degrees), ADE, MADE, frechet (units of the inputs: steps for the model's
waypoints, metres after :func:`to_metres`), arrival_acc, WF, angle_1..angle_H, distance_1..distance_H.
``frechet`` is not in the authors' code: it is the true discrete Frechet distance the paper names
MADE after, between the polylines ``[origin, p_1..p_H]`` and ``[origin, w_1..w_H]``. Both include
the origin because egocentric waypoints are relative to the current pose, where both paths start.
With the index-aligned coupling always available, ``frechet <= MADE`` sample by sample.
"""

from __future__ import annotations

import warnings
from typing import Literal

import numpy as np

Mode = Literal["exact", "official"]
NonFinite = Literal["raise", "drop", "batch"]
NONFINITE_DROPPED = "nonfinite_dropped"  # result key: samples dropped for NaN/inf predictions
NAN_BATCHES_DROPPED = "nan_batches_dropped"  # official result key: batches nanmean dropped
_TORCH_COS_EPS = 1e-8  # torch.nn.functional.cosine_similarity's default eps


# ----------------------------------------------------------------------------- validation


def _is_real(a: np.ndarray) -> bool:
    return np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)


def _check_waypoints(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pred, gt = np.asarray(pred), np.asarray(gt)
    for name, a in (("pred", pred), ("gt", gt)):
        if a.ndim != 3 or a.shape[-1] != 2:
            raise ValueError(f"metrics: {name} has shape {a.shape}, expected (N, H, 2)")
        if not _is_real(a):  # complex would pass np.number and give angles of nothing
            raise ValueError(f"metrics: {name} has dtype {a.dtype}, expected a real number type")
    if pred.shape != gt.shape:
        raise ValueError(f"metrics: pred shape {pred.shape} != gt shape {gt.shape}")
    if pred.shape[0] == 0 or pred.shape[1] == 0:
        raise ValueError(f"metrics: pred and gt have shape {pred.shape}, expected N >= 1 and H >= 1")
    return pred, gt


def _check_finite_gt(gt: np.ndarray) -> None:
    bad = ~np.isfinite(gt).all(axis=(1, 2))
    if bad.any():
        rows = np.flatnonzero(bad)
        raise ValueError(
            f"metrics: gt holds NaN/inf in {rows.size} sample(s) (first rows {rows[:5].tolist()}); "
            "ground-truth waypoints must be finite"
        )


def _check_per_sample(name: str, a: np.ndarray | None, n: int) -> np.ndarray | None:
    if a is None:
        return None
    a = np.asarray(a)
    if a.ndim == 2 and a.shape[1] == 1:  # (N, 1) logits straight from an arrival head
        a = a[:, 0]
    if a.shape != (n,):
        raise ValueError(f"metrics: {name} has shape {a.shape}, expected ({n},) (one per sample)")
    if not (_is_real(a) or a.dtype == np.bool_):
        raise ValueError(f"metrics: {name} has dtype {a.dtype}, expected real numbers")
    return a


# ----------------------------------------------------------------------------- per sample


def _angles_exact(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Angle in degrees between p_f and w_f, float64, defined zero case.

    ``atan2(|u x v|, u . v)`` of the unit vectors is arccos of the clamped cosine, without
    arccos's sqrt(machine eps) error next to 0 and 180 degrees (parallel vectors give exactly 0).
    Normalising first keeps tiny vectors from underflowing.
    """
    pred, gt = pred.astype(np.float64), gt.astype(np.float64)
    pn, gn = np.hypot(pred[..., 0], pred[..., 1]), np.hypot(gt[..., 0], gt[..., 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        u, v = pred / pn[..., None], gt / gn[..., None]
    cross = u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]
    dot = u[..., 0] * v[..., 0] + u[..., 1] * v[..., 1]
    angle = np.degrees(np.arctan2(np.abs(cross), dot))
    p_zero, g_zero = pn == 0, gn == 0
    return np.where(p_zero & g_zero, 0.0, np.where(p_zero | g_zero, 90.0, angle))


def _angles_official(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """torch.acos(F.cosine_similarity(p, w)) * 180 / pi in float32, NaN where cos leaves [-1, 1]."""
    pred, gt = pred.astype(np.float32), gt.astype(np.float32)
    eps = np.float32(_TORCH_COS_EPS)
    pn = np.maximum(np.sqrt(np.sum(pred * pred, axis=-1)), eps)
    gn = np.maximum(np.sqrt(np.sum(gt * gt, axis=-1)), eps)
    cos = np.sum(pred / pn[..., None] * (gt / gn[..., None]), axis=-1)
    with np.errstate(invalid="ignore"):  # the NaN is the quirk being reproduced
        return np.arccos(cos) * np.float32(180) / np.float32(np.pi)


def per_sample(pred: np.ndarray, gt: np.ndarray, mode: Mode = "exact") -> tuple[np.ndarray, np.ndarray]:
    """Per-sample, per-step errors: ``(angle_NxH degrees, dist_NxH)``, float64 (exact) or float32
    (official). ``dist_f = ||p_f - w_f||``. NaN in ``pred`` propagates; ``gt`` must be finite."""
    pred, gt = _check_waypoints(pred, gt)
    _check_finite_gt(gt)
    if mode == "exact":
        diff = pred.astype(np.float64) - gt.astype(np.float64)
        return _angles_exact(pred, gt), np.hypot(diff[..., 0], diff[..., 1])
    if mode == "official":
        diff = pred.astype(np.float32) - gt.astype(np.float32)
        return _angles_official(pred, gt), np.sqrt(np.sum(diff * diff, axis=-1))
    raise ValueError(f"metrics: mode={mode!r}, expected 'exact' or 'official'")


def discrete_frechet(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Discrete Frechet distance per sample, ``(N,)`` float64, between ``[0, p_1..p_H]`` and ``[0, w_1..w_H]``.

    Dynamic programme over couplings (Eiter & Mannila 1994), vectorised over samples:
    ``ca[i, j] = max(d(P_i, Q_j), min(ca[i-1, j], ca[i-1, j-1], ca[i, j-1]))``.
    """
    pred, gt = _check_waypoints(pred, gt)
    origin = np.zeros((pred.shape[0], 1, 2))
    p_NxKx2 = np.concatenate([origin, pred.astype(np.float64)], axis=1)
    q_NxKx2 = np.concatenate([origin, gt.astype(np.float64)], axis=1)
    delta = p_NxKx2[:, :, None, :] - q_NxKx2[:, None, :, :]
    d_NxKxK = np.hypot(delta[..., 0], delta[..., 1])
    k = d_NxKxK.shape[1]
    ca = np.empty_like(d_NxKxK)
    ca[:, 0, 0] = d_NxKxK[:, 0, 0]
    for i in range(1, k):
        ca[:, i, 0] = np.maximum(ca[:, i - 1, 0], d_NxKxK[:, i, 0])
        ca[:, 0, i] = np.maximum(ca[:, 0, i - 1], d_NxKxK[:, 0, i])
    for i in range(1, k):
        for j in range(1, k):
            prev = np.minimum(np.minimum(ca[:, i - 1, j], ca[:, i - 1, j - 1]), ca[:, i, j - 1])
            ca[:, i, j] = np.maximum(prev, d_NxKxK[:, i, j])
    return ca[:, -1, -1]


def to_metres(waypoints_steps: np.ndarray, step_scale: np.ndarray) -> np.ndarray:
    """Waypoints ``(N, H, 2)`` in step units -> metres, times each sample's ``step_scale (N,)``
    (metres per 1 Hz step, docs/REFERENCE.md, "Sampler"). Metrics of the converted arrays are then in metres."""
    w = np.asarray(waypoints_steps)
    s = np.asarray(step_scale)
    if w.ndim != 3 or w.shape[-1] != 2:
        raise ValueError(f"to_metres: waypoints_steps has shape {w.shape}, expected (N, H, 2)")
    if s.shape != (w.shape[0],):
        raise ValueError(f"to_metres: step_scale has shape {s.shape}, expected ({w.shape[0]},)")
    if not (_is_real(w) and _is_real(s)):
        raise ValueError(f"to_metres: expected real numbers, got dtypes {w.dtype} and {s.dtype}")
    if not (np.isfinite(s).all() and (s > 0).all()):
        raise ValueError("to_metres: step_scale must be finite and > 0 (metres per step)")
    return w * s[:, None, None]


# ----------------------------------------------------------------------------- aggregation


def _summarise(
    angle: np.ndarray,  # (..., B, H)
    dist: np.ndarray,  # (..., B, H)
    frechet: np.ndarray,  # (..., B)
    correct: np.ndarray | None,  # (..., B) 1.0 where the arrival prediction is right
    w: np.ndarray,  # (..., B), sums to 1 over B
) -> dict[str, np.ndarray]:
    """Weighted means over the sample axis; leading axes (batches) are kept. NaN propagates."""
    h = angle.shape[-1]
    angle_step = np.einsum("...b,...bh->...h", w, angle)
    dist_step = np.einsum("...b,...bh->...h", w, dist)
    factor = np.linspace(1.0 / h, 1.0, h, dtype=angle.dtype)  # far steps weigh more for distance
    out = {
        # Mean over steps of the per-step means == mean over all (sample, step) pairs.
        "AOE": angle_step.mean(axis=-1),
        "MAOE": np.einsum("...b,...b->...", w, angle.max(axis=-1)),
        "ADE": dist_step.mean(axis=-1),
        "MADE": np.einsum("...b,...b->...", w, dist.max(axis=-1)),
        "frechet": np.einsum("...b,...b->...", w, frechet),
        "arrival_acc": (
            np.full(w.shape[:-1], np.nan) if correct is None else np.einsum("...b,...b->...", w, correct)
        ),
        "WF": 0.1 * angle_step @ factor[::-1] + dist_step @ factor,
    }
    for f in range(h):
        out[f"angle_{f + 1}"] = angle_step[..., f]
        out[f"distance_{f + 1}"] = dist_step[..., f]
    return out


def _nanmean_over_batches(per_batch: np.ndarray) -> float:
    with warnings.catch_warnings():  # an all-NaN key is a legitimate NaN result, not a warning
        warnings.simplefilter("ignore", RuntimeWarning)
        return float(np.nanmean(per_batch.astype(np.float64)))


def trajectory_metrics(
    pred: np.ndarray,
    gt: np.ndarray,
    arrival_logits: np.ndarray | None = None,
    arrival_labels: np.ndarray | None = None,
    mode: Mode = "exact",
    batch_size: int | None = None,
    weights: np.ndarray | None = None,
    nonfinite: NonFinite | None = None,
) -> dict[str, float]:
    """The benchmark metrics of predicted vs. ground-truth waypoints (see the module docstring).

    Args:
      pred, gt: ``(N, H, 2)`` egocentric waypoints in the same units. ``gt`` must be finite.
      arrival_logits, arrival_labels: ``(N,)`` (or ``(N, 1)`` logits) and labels in {0, 1};
        both or neither. ``arrival_acc = mean((sigmoid(logit) >= 0.5) == label)``, NaN without them.
      mode: ``"exact"`` or ``"official"``.
      batch_size: the official mode's batch (required there, ignored by exact mode).
      weights: ``(N,)`` per-sample weights >= 0 (0 = padding). Exact mode takes a weighted mean;
        official mode accepts only {0, 1} and drops the zero rows before batching.
      nonfinite: what a sample whose predicted waypoints hold NaN/inf, or whose arrival logit is
        NaN, does. ``"raise"`` (exact mode's default): a ValueError saying how many rows.
        ``"drop"``: drop those samples and count them under ``nonfinite_dropped``. ``"batch"``
        (official mode's default, the authors' quirk): keep them; their batch's metrics turn NaN
        and ``nanmean`` drops the batch, counted under ``nan_batches_dropped``. A NaN logit is
        never counted as a correct arrival prediction.
    """
    if mode not in ("exact", "official"):
        raise ValueError(f"metrics: mode={mode!r}, expected 'exact' or 'official'")
    if nonfinite is None:
        nonfinite = "raise" if mode == "exact" else "batch"
    if nonfinite not in ("raise", "drop", "batch") or (nonfinite == "batch" and mode == "exact"):
        raise ValueError(f"metrics: nonfinite={nonfinite!r}, expected 'raise' or 'drop'"
                         + (" or (official mode) 'batch'" if mode == "official" else ""))
    pred, gt = _check_waypoints(pred, gt)
    n = pred.shape[0]
    logits = _check_per_sample("arrival_logits", arrival_logits, n)
    labels = _check_per_sample("arrival_labels", arrival_labels, n)
    if (logits is None) != (labels is None):
        raise ValueError("metrics: pass arrival_logits and arrival_labels together, or neither")
    if labels is not None and not np.isin(labels, (0, 1)).all():
        raise ValueError("metrics: arrival_labels must be 0/1 (or bool)")
    w = np.ones(n) if weights is None else _check_per_sample("weights", weights, n).astype(np.float64)
    if not (np.isfinite(w).all() and (w >= 0).all() and w.sum() > 0):
        raise ValueError("metrics: weights must be finite, >= 0 and not all zero")

    # Zero-weight rows are padding: drop them before anything looks at their values.
    keep = w > 0
    bad = keep & ~np.isfinite(pred).all(axis=(1, 2))
    if logits is not None:
        bad |= keep & np.isnan(logits.astype(np.float64))
    dropped = int(bad.sum())
    if dropped and nonfinite == "raise":
        rows = np.flatnonzero(bad)
        raise ValueError(
            f"metrics: predictions hold NaN/inf in {dropped} of {int(keep.sum())} sample(s) (first rows "
            f"{rows[:5].tolist()}); the model diverged? pass nonfinite='drop' to drop and count them")
    if nonfinite == "drop":
        if dropped == int(keep.sum()):
            raise ValueError(f"metrics: every one of the {dropped} sample(s) has NaN/inf predictions")
        keep &= ~bad
    pred, gt, w = pred[keep], gt[keep], w[keep]
    correct = None
    if logits is not None:
        logits, labels = logits[keep], labels[keep] == 1
    _check_finite_gt(gt)

    if mode == "exact":
        angle, dist = per_sample(pred, gt, "exact")
        if logits is not None:  # sigmoid(l) >= 0.5 <=> l >= 0, without the rounding
            correct = (((logits >= 0) == labels) & ~np.isnan(logits.astype(np.float64))).astype(np.float64)
        summary = _summarise(angle, dist, discrete_frechet(pred, gt), correct, w / w.sum())
        out = {k: float(v) for k, v in summary.items()}
    else:
        out = _official(pred, gt, logits, labels, w, batch_size)
    if nonfinite == "drop":
        out[NONFINITE_DROPPED] = float(dropped)
    return out


def _official(
    pred: np.ndarray,
    gt: np.ndarray,
    logits: np.ndarray | None,
    labels: np.ndarray | None,  # bool
    w: np.ndarray,
    batch_size: int | None,
) -> dict[str, float]:
    if not isinstance(batch_size, (int, np.integer)) or isinstance(batch_size, bool) or batch_size < 1:
        raise ValueError(f"metrics: official mode needs an integer batch_size >= 1, got {batch_size!r}")
    if not (w == 1).all():
        raise ValueError("metrics: official mode takes weights in {0, 1} only (0 = padding row)")
    n_batches = pred.shape[0] // batch_size  # drop_last, like the authors' test loader
    if n_batches == 0:
        raise ValueError(
            f"metrics: official mode drops the last partial batch; {pred.shape[0]} sample(s) "
            f"make no full batch of {batch_size}"
        )
    m = n_batches * batch_size
    pred, gt = pred[:m].astype(np.float32), gt[:m].astype(np.float32)
    angle, dist = per_sample(pred, gt, "official")
    correct = None
    if logits is not None:
        with np.errstate(over="ignore"):  # exp overflow -> sigmoid 0, as in torch
            prob = 1 / (1 + np.exp(-logits[:m].astype(np.float32)))
        hit = ((prob >= 0.5) == labels[:m]) & ~np.isnan(prob)  # torch would count NaN vs label 0
        correct = hit.astype(np.float32).reshape(n_batches, batch_size)
    h = angle.shape[-1]
    summary = _summarise(
        angle.reshape(n_batches, batch_size, h),
        dist.reshape(n_batches, batch_size, h),
        discrete_frechet(pred, gt).reshape(n_batches, batch_size),
        correct,
        np.full((n_batches, batch_size), 1 / batch_size, np.float32),
    )
    out = {k: _nanmean_over_batches(v) for k, v in summary.items()}
    nan_batch = np.zeros(n_batches, dtype=bool)
    for k, v in summary.items():
        if k != "arrival_acc" or correct is not None:  # arrival_acc is NaN by design without logits
            nan_batch |= np.isnan(v)
    out[NAN_BATCHES_DROPPED] = float(nan_batch.sum())
    return out
