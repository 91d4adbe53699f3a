"""Closed-loop significance: exact intervals and tests against closed forms computed here by hand."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from urbannav_jax.sim import significance as sig
from urbannav_jax.tables import to_markdown


def fisher_by_hand(a: int, n_a: int, b: int, n_b: int) -> float:
    """Two-sided Fisher: the hypergeometric tables at most as likely as the one seen."""
    k, n = a + b, n_a + n_b

    def prob(x):
        return math.comb(n_a, x) * math.comb(n_b, k - x) / math.comb(n, k)

    seen = prob(a)
    return sum(prob(x) for x in range(max(0, k - n_b), min(k, n_a) + 1) if prob(x) <= seen * (1 + 1e-7))


def test_exact_interval_of_a_success_rate():
    low, high = sig.success_interval(0, 10)
    assert low == 0.0 and high == pytest.approx(1 - 0.025 ** (1 / 10), rel=1e-9)  # the closed form at k = 0
    low, high = sig.success_interval(10, 10)
    assert high == 1.0 and low == pytest.approx(0.025 ** (1 / 10), rel=1e-9)
    low, high = sig.success_interval(5, 10)
    assert low == pytest.approx(0.187086, abs=1e-6) and high == pytest.approx(0.812914, abs=1e-6)
    assert all(math.isnan(v) for v in sig.success_interval(0, 0))


def test_mcnemar_is_the_binomial_test_on_the_discordant_episodes():
    assert sig.mcnemar_exact(14, 0) == pytest.approx(2 * 0.5 ** 14, rel=1e-12)
    assert sig.mcnemar_exact(3, 5) == pytest.approx(min(1.0, 2 * sum(math.comb(8, i) for i in range(4)) / 2 ** 8))
    assert sig.mcnemar_exact(0, 0) == 1.0


@pytest.mark.parametrize("a, n_a, b, n_b", [(14, 570, 0, 570), (53, 100, 39, 100), (3, 12, 9, 12), (0, 5, 0, 5)])
def test_fisher_matches_the_hypergeometric_sum(a, n_a, b, n_b):
    assert sig.fisher_exact(a, n_a, b, n_b) == pytest.approx(fisher_by_hand(a, n_a, b, n_b), rel=1e-9)


def test_methods_are_compared_on_the_episodes_they_share():
    eps = [SimpleNamespace(episode_id=f"e{i}", split="seen" if i < 6 else "unseen") for i in range(10)]
    won = {"policy": {0, 1, 2, 3, 6, 7}, "control": {0, 6, 8}, "oracle": set(range(10))}
    results = [SimpleNamespace(method=m, episode_id=e.episode_id, success=int(e.episode_id[1:]) in won[m])
               for m in won for e in eps]
    out = sig.compare(eps, results, reference="policy")
    assert list(out) == ["seen", "unseen", "all"]
    c = out["all"]["control"]
    assert (c["episodes"], c["successes"], c["only_this"], c["only_reference"]) == (10, 3, 1, 4)
    assert c["mcnemar_p"] == pytest.approx(sig.mcnemar_exact(1, 4)) and c["against"] == "policy"
    assert c["fisher_p"] == pytest.approx(fisher_by_hand(3, 10, 6, 10))
    assert out["seen"]["policy"]["successes"] == 4 and "mcnemar_p" not in out["seen"]["policy"]
    assert out["unseen"]["oracle"]["interval_95"][1] == 1.0
    md = to_markdown(sig.table(out, "all"))
    assert "McNemar p" in md and "| control | 10 | 30.00 |" in md and f"{sig.mcnemar_exact(1, 4):.3g}" in md


@pytest.mark.parametrize("quoted, counts, digits", [
    ("14 of 570 against 0 (Fisher's exact test, p = 0.0001)", (14, 570, 0, 570), 4),
    ("23 of\n570 against 8, p = 0.01", (23, 570, 8, 570), 2),
    ("the turns gap is 17 points (p = 0.01)", (78, 139, 38, 97), 2),
    ("the success\ngap on routes with a decision 18 against 7 (p = 0.04)", (18, 570, 7, 570), 2),
])
def test_the_p_values_the_study_quotes_are_this_modules(quoted, counts, digits):
    from pathlib import Path

    # docs/research/grounding.md
    reference = Path(__file__).resolve().parents[1] / "docs" / "research" / "grounding.md"
    text = reference.read_text(encoding="utf-8")
    assert quoted in text
    assert f"{sig.fisher_exact(*counts):.{digits}f}" == quoted.rsplit("p = ", 1)[1].rstrip(")")
