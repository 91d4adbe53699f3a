"""The metrics (docs/REFERENCE.md, "Metrics"): hand-computed values for every key, both modes, quirks, validation."""

import math
import subprocess
import sys
import warnings

import numpy as np
import pytest

from urbannav_jax import metrics
from urbannav_jax.metrics import discrete_frechet, per_sample, to_metres, trajectory_metrics

R2 = math.sqrt(2.0)

# Two samples, horizon 2, small enough to score by hand:
#   sample 0: step 1 pred (1,0) vs gt (0,1): 90 deg, dist sqrt2; step 2 equal: 0, 0.
#   sample 1: step 1 pred (1,1) vs gt (1,0): 45 deg, dist 1;     step 2 equal: 0, 0.
PRED = np.array([[[1.0, 0.0], [0.0, 2.0]], [[1.0, 1.0], [2.0, 0.0]]])
GT = np.array([[[0.0, 1.0], [0.0, 2.0]], [[1.0, 0.0], [2.0, 0.0]]])
LOGITS = np.array([2.0, -1.0])  # predicts arrived, not arrived
LABELS = np.array([1.0, 1.0])  # both arrived -> one right
HAND = {
    "angle_1": (90 + 45) / 2,
    "angle_2": 0.0,
    "AOE": (90 + 45 + 0 + 0) / 4,
    "MAOE": (90 + 45) / 2,
    "distance_1": (R2 + 1) / 2,
    "distance_2": 0.0,
    "ADE": (R2 + 1) / 4,
    "MADE": (R2 + 1) / 2,
    # Sample 0: P = [0, (1,0), (0,2)], Q = [0, (0,1), (0,2)]. (1,0) is >= 1 from every Q point and
    # the coupling (P0,Q0) (P1,Q0) (P2,Q1) (P2,Q2) reaches 1. Sample 1: (1,1) is 1 from (1,0) and
    # the aligned coupling reaches 1. So 1 each, below MADE.
    "frechet": 1.0,
    "arrival_acc": 0.5,
    # H = 2: linspace(1/2, 1, 2) = [0.5, 1]; angles take it reversed.
    "WF": 0.1 * (67.5 * 1.0 + 0.0 * 0.5) + ((R2 + 1) / 2 * 0.5 + 0.0 * 1.0),
}


def test_every_key_by_hand_exact():
    m = trajectory_metrics(PRED, GT, LOGITS, LABELS)
    assert set(m) == set(HAND)
    for k, v in HAND.items():
        assert m[k] == pytest.approx(v, abs=1e-12), k
    assert m["frechet"] < m["MADE"]


def test_official_matches_hand_values_on_one_clean_batch():
    m = trajectory_metrics(PRED, GT, LOGITS, LABELS, mode="official", batch_size=2)
    for k, v in HAND.items():
        assert m[k] == pytest.approx(v, rel=1e-6, abs=1e-5), k


def test_keys_follow_the_horizon_and_arrival_defaults_to_nan():
    rng = np.random.default_rng(0)
    gt = rng.normal(size=(4, 8, 2))
    m = trajectory_metrics(gt + 0.1, gt)
    assert {f"angle_{f}" for f in range(1, 9)} | {f"distance_{f}" for f in range(1, 9)} <= set(m)
    assert "angle_9" not in m
    assert math.isnan(m["arrival_acc"])
    assert all(isinstance(v, float) for v in m.values())


def test_per_sample_shapes_and_values():
    angle, dist = per_sample(PRED, GT)
    np.testing.assert_allclose(angle, [[90, 0], [45, 0]], atol=1e-12)
    np.testing.assert_allclose(dist, [[R2, 0], [1, 0]], atol=1e-12)
    angle32, _ = per_sample(PRED, GT, mode="official")
    assert angle32.dtype == np.float32


def test_zero_vectors_exact_mode():
    gt = np.array([[[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]]])
    pred = np.array([[[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]]])
    angle, _ = per_sample(pred, gt)
    # both zero: standing still predicted exactly -> 0; one zero (either side): undefined -> 90
    np.testing.assert_array_equal(angle, [[0.0, 90.0, 90.0]])


def test_zero_vectors_official_mode_score_90_even_when_both_zero():
    gt = np.array([[[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]]])
    pred = np.array([[[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]]])
    angle, _ = per_sample(pred, gt, mode="official")
    np.testing.assert_allclose(angle, [[90.0, 90.0, 90.0]], rtol=1e-6)


def test_tiny_vectors_keep_their_direction_in_exact_mode():
    pred = np.array([[[1e-200, 0.0]]])
    gt = np.array([[[0.0, 1e-200]]])
    assert per_sample(pred, gt)[0][0, 0] == pytest.approx(90.0)
    assert per_sample(pred, pred)[0][0, 0] == pytest.approx(0.0)


def _float32_self_cosine(v):
    v = np.asarray(v, np.float32)
    u = v / np.sqrt(np.sum(v * v))
    return np.sum(u * u)


def test_cosine_rounding_past_one_is_nan_in_official_and_clamped_in_exact():
    v = (0.3, 0.3)
    assert _float32_self_cosine(v) > 1  # the premise: float32 rounds this self-cosine past 1
    angle32, _ = per_sample(np.array([[v]]), np.array([[v]]), mode="official")
    assert np.isnan(angle32[0, 0])
    angle64, _ = per_sample(np.array([[v]]), np.array([[v]]))
    assert angle64[0, 0] == pytest.approx(0.0, abs=1e-6)


def test_official_batches_drop_last_and_nanmean_drops_nan_batches():
    v = [0.3, 0.3]
    # batch 0 = samples 0, 1: sample 0 step 1 is the NaN quirk, everything else exact hits.
    # batch 1 = samples 2, 3: each is 90 deg off at step 1 with dist sqrt2.
    # sample 4 is in no full batch of 2 and is dropped (drop_last), however wrong it is.
    gt = np.array([[v, [1, 0]], [[1, 0], [1, 0]], [[0, 1], [1, 0]], [[0, 1], [1, 0]], [[1, 0], [1, 0]]], float)
    pred = np.array([[v, [1, 0]], [[1, 0], [1, 0]], [[1, 0], [1, 0]], [[1, 0], [1, 0]], [[-50, 0], [-50, 0]]])
    m = trajectory_metrics(pred, gt, mode="official", batch_size=2)
    # Angle keys and WF come from batch 1 alone (batch 0 is NaN there).
    assert m["AOE"] == pytest.approx((90 + 90 + 0 + 0) / 4, rel=1e-6)
    assert m["MAOE"] == pytest.approx(90.0, rel=1e-6)
    assert m["angle_1"] == pytest.approx(90.0, rel=1e-6)
    assert m["angle_2"] == pytest.approx(0.0, abs=1e-5)
    assert m["WF"] == pytest.approx(0.1 * 90 * 1.0 + R2 * 0.5, rel=1e-6)
    # Distance keys average both batches: batch 0 is 0, batch 1 is sqrt2 at step 1.
    assert m["distance_1"] == pytest.approx((0 + R2) / 2, rel=1e-6)
    assert m["ADE"] == pytest.approx((0 + R2 / 2) / 2, rel=1e-6)
    assert m["MADE"] == pytest.approx((0 + R2) / 2, rel=1e-6)

    # Exact mode: all five samples, clamped cosine (the quirk step scores 0 deg).
    e = trajectory_metrics(pred, gt)
    assert e["angle_1"] == pytest.approx((0 + 0 + 90 + 90 + 180) / 5, abs=1e-6)
    assert e["MADE"] == pytest.approx((0 + 0 + R2 + R2 + 51) / 5)


def test_official_all_nan_key_is_nan_without_warning():
    v = [[0.3, 0.3]]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m = trajectory_metrics(np.array([v, v]), np.array([v, v]), mode="official", batch_size=2)
    assert math.isnan(m["AOE"]) and math.isnan(m["WF"])
    assert m["ADE"] == 0.0


def test_official_arrival_uses_float32_sigmoid():
    # sigmoid(-1e-9) rounds to exactly 0.5 in float32, so the official code calls it "arrived";
    # exact mode thresholds the logit at 0 (the same test without rounding).
    pred = gt = np.ones((2, 1, 2))
    logits, labels = np.array([-1e-9, 3.0]), np.array([1, 1])
    assert trajectory_metrics(pred, gt, logits, labels, mode="official", batch_size=2)["arrival_acc"] == 1.0
    assert trajectory_metrics(pred, gt, logits, labels)["arrival_acc"] == 0.5
    # (N, 1) logits straight from the head, bool labels
    m = trajectory_metrics(pred, gt, logits[:, None] + 1, labels.astype(bool))
    assert m["arrival_acc"] == 1.0


def test_frechet_includes_the_origin_and_differs_from_made():
    # GT leaves the origin slowly, pred jumps ahead and waits: pointwise the first step is 1.9 off,
    # but both paths start at the origin, so the coupling pairs (0,0)~(0.1,0) and then (2,0)~(2,0).
    pred = np.array([[[2.0, 0.0], [2.0, 0.0]]])
    gt = np.array([[[0.1, 0.0], [2.0, 0.0]]])
    assert discrete_frechet(pred, gt)[0] == pytest.approx(0.1)
    m = trajectory_metrics(pred, gt)
    assert m["frechet"] == pytest.approx(0.1) and m["MADE"] == pytest.approx(1.9)


def test_frechet_is_zero_for_a_retimed_path_and_never_above_made():
    pred = np.array([[[1.0, 0.0], [1.0, 0.0], [2.0, 0.0]]])  # same path, stops one step earlier
    gt = np.array([[[1.0, 0.0], [2.0, 0.0], [2.0, 0.0]]])
    assert discrete_frechet(pred, gt)[0] == 0.0
    rng = np.random.default_rng(1)
    p, g = rng.normal(size=(64, 8, 2)), rng.normal(size=(64, 8, 2))
    _, dist = per_sample(p, g)
    fr = discrete_frechet(p, g)
    assert (fr <= dist.max(axis=1) + 1e-12).all() and (fr > 0).all()


def test_weights_mask_padding_and_weight_samples():
    rng = np.random.default_rng(2)
    gt = rng.normal(size=(3, 4, 2))
    pred = gt + rng.normal(scale=0.3, size=gt.shape)
    logits, labels = rng.normal(size=3), np.array([1, 0, 1])
    pad_pred, pad_gt = pred.copy(), gt.copy()
    pad_pred[2], pad_gt[2] = 1e6, np.nan  # padding rows may hold anything, NaN included
    masked = trajectory_metrics(pad_pred, pad_gt, logits, labels, weights=np.array([1, 1, 0]))
    assert masked == pytest.approx(trajectory_metrics(pred[:2], gt[:2], logits[:2], labels[:2]))
    doubled = trajectory_metrics(pred[:2], gt[:2], logits[:2], labels[:2], weights=np.array([2.0, 1.0]))
    idx = [0, 0, 1]
    assert doubled == pytest.approx(trajectory_metrics(pred[idx], gt[idx], logits[idx], labels[idx]))
    # official mode drops zero-weight rows before batching
    off = trajectory_metrics(pad_pred, pad_gt, weights=np.array([1, 1, 0]), mode="official", batch_size=2)
    ref = trajectory_metrics(pred[:2], gt[:2], mode="official", batch_size=2)
    assert off == pytest.approx(ref, nan_ok=True)
    with pytest.raises(ValueError, match="weights in"):
        trajectory_metrics(pred, gt, weights=np.array([0.5, 1, 1]), mode="official", batch_size=1)


def test_to_metres_scales_each_sample():
    w = np.ones((2, 3, 2))
    np.testing.assert_allclose(to_metres(w, np.array([0.5, 2.0]))[:, 0, 0], [0.5, 2.0])
    m_steps = trajectory_metrics(w * 2, w)
    m_metres = trajectory_metrics(to_metres(w * 2, np.array([3.0, 3.0])), to_metres(w, np.array([3.0, 3.0])))
    assert m_metres["ADE"] == pytest.approx(3 * m_steps["ADE"]) and m_metres["AOE"] == m_steps["AOE"]
    with pytest.raises(ValueError, match="step_scale"):
        to_metres(w, np.array([1.0, 0.0]))
    with pytest.raises(ValueError, match="step_scale has shape"):
        to_metres(w, np.ones(3))


_Z, _O = np.zeros((2, 8, 2)), np.ones((2, 8, 2))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(pred=_Z, gt=np.zeros((2, 7, 2))), "pred shape"),
        (dict(pred=np.zeros((8, 2)), gt=np.zeros((8, 2))), r"expected \(N, H, 2\)"),
        (dict(pred=np.zeros((2, 8, 3)), gt=np.zeros((2, 8, 3))), r"expected \(N, H, 2\)"),
        (dict(pred=np.zeros((0, 8, 2)), gt=np.zeros((0, 8, 2))), "N >= 1"),
        (dict(pred=_Z, gt=np.full((2, 8, 2), np.nan)), "gt holds NaN"),
        (dict(pred=_Z, gt=_O, mode="fast"), "mode="),
        (dict(pred=_Z, gt=_O, mode="official"), "batch_size"),
        (dict(pred=_Z, gt=_O, mode="official", batch_size=2.0), "batch_size"),
        (dict(pred=_Z, gt=_O, mode="official", batch_size=3), "no full batch"),
        (dict(pred=_Z, gt=_O, arrival_logits=np.zeros(2)), "together"),
        (dict(pred=_Z, gt=_O, arrival_logits=np.zeros(2), arrival_labels=[0, 2]), "0/1"),
        (dict(pred=_Z, gt=_O, arrival_logits=np.zeros(3), arrival_labels=np.zeros(3)), "logits has shape"),
        (dict(pred=_Z, gt=_O, weights=np.zeros(2)), "not all zero"),
        (dict(pred=_Z, gt=_O, weights=np.array([1.0, -1.0])), ">= 0"),
    ],
)
def test_bad_input_raises_clear_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        trajectory_metrics(**kwargs)


def test_nan_prediction_is_an_error_in_exact_mode_or_dropped_and_counted():
    gt = np.ones((3, 2, 2))
    pred = gt.copy()
    pred[0, 0, 0] = np.nan
    pred[2, 1, 1] = np.inf
    with pytest.raises(ValueError, match=r"NaN/inf in 2 of 3 sample\(s\) \(first rows \[0, 2\]\)"):
        trajectory_metrics(pred, gt)
    m = trajectory_metrics(pred, gt, nonfinite="drop")
    assert m["nonfinite_dropped"] == 2 and m["AOE"] == 0.0 and m["ADE"] == 0.0
    clean = trajectory_metrics(gt, gt)
    assert "nonfinite_dropped" not in clean  # the key is there only when asked to drop


def test_nan_logit_is_never_a_correct_arrival():
    gt = np.ones((2, 2, 2))
    labels = np.array([0, 0])
    with pytest.raises(ValueError, match="1 of 2"):
        trajectory_metrics(gt, gt, np.array([np.nan, -1.0]), labels)
    m = trajectory_metrics(gt, gt, np.array([np.nan, -1.0]), labels, nonfinite="drop")
    assert m["arrival_acc"] == 1.0 and m["nonfinite_dropped"] == 1
    # official mode keeps the row (its quirk) but a NaN logit still scores as wrong
    o = trajectory_metrics(gt, gt, np.array([np.nan, -1.0]), labels, mode="official", batch_size=2)
    assert o["arrival_acc"] == 0.5


def test_official_mode_counts_the_nan_batches_it_drops():
    gt = np.ones((4, 2, 2))
    pred = gt.copy()
    pred[1, 0, 0] = np.nan  # batch 0 of 2
    m = trajectory_metrics(pred, gt, mode="official", batch_size=2)
    assert m["nan_batches_dropped"] == 1 and m["ADE"] == pytest.approx(0.0, abs=1e-6)
    assert trajectory_metrics(gt, gt, mode="official", batch_size=2)["nan_batches_dropped"] == 0


@pytest.mark.parametrize("which", ["pred", "gt", "logits"])
def test_complex_input_is_refused(which):
    gt = np.ones((2, 2, 2))
    args = {"pred": gt.copy(), "gt": gt.copy(), "logits": np.zeros(2)}
    args[which] = args[which].astype(np.complex128)
    with pytest.raises(ValueError, match="expected (a )?real"):
        trajectory_metrics(args["pred"], args["gt"], args["logits"], np.zeros(2))


def test_metrics_imports_numpy_only():
    heavy = ("jax", "flax", "optax", "torch", "scipy", "grain")
    code = f"import sys, urbannav_jax.metrics; print([m for m in sys.modules if m.split('.')[0] in {heavy}])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    assert metrics.__name__ == "urbannav_jax.metrics"
