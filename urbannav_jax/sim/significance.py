"""How sure a closed-loop comparison is: exact intervals and tests on the episodes themselves.

Every method drives the same episodes (same cities, goals, conditions and seeds), so a method
against the reference (the run's own policy) is a paired comparison of binary outcomes:
McNemar's exact test, a two-sided binomial test on the discordant episodes (the ones exactly one
of the two succeeded on). Fisher's exact test on the 2 x 2 table of successes is given beside it
for readers who compare unpaired rates. A success rate's interval is Clopper-Pearson's exact
95% interval. SciPy (a dependency of JAX) computes all three.
"""

from __future__ import annotations

from collections.abc import Sequence

from urbannav_jax.sim.episodes import Episode
from urbannav_jax.sim.rollout import EpisodeResult
from urbannav_jax.tables import Column, Table

LEVEL = 0.95


def success_interval(successes: int, episodes: int, level: float = LEVEL) -> tuple[float, float]:
    """Clopper-Pearson exact interval of a success rate (NaN, NaN for no episodes)."""
    from scipy import stats

    if episodes == 0:
        return float("nan"), float("nan")
    ci = stats.binomtest(successes, episodes).proportion_ci(confidence_level=level, method="exact")
    return float(ci.low), float(ci.high)


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided p of McNemar's exact test from the discordant counts (1.0 when there are none)."""
    from scipy import stats

    n = only_a + only_b
    return 1.0 if n == 0 else float(stats.binomtest(only_a, n, 0.5).pvalue)


def fisher_exact(success_a: int, n_a: int, success_b: int, n_b: int) -> float:
    """Two-sided p of Fisher's exact test on [[a successes, a failures], [b successes, b failures]]."""
    from scipy import stats

    return float(stats.fisher_exact([[success_a, n_a - success_a], [success_b, n_b - success_b]]).pvalue)


def compare(episodes: Sequence[Episode], results: Sequence[EpisodeResult], reference: str) -> dict:
    """``{split | "all": {method: {...}}}``: each method's success with its interval and, for every
    method but ``reference``, the paired and the unpaired test against ``reference`` on the
    episodes both drove."""
    by_id = {e.episode_id: e for e in episodes}
    outcome = {(r.method, r.episode_id): r.success for r in results}
    methods = list(dict.fromkeys(r.method for r in results))
    splits = list(dict.fromkeys(by_id[r.episode_id].split for r in results))
    out: dict = {}
    for split in (*splits, "all"):
        ids = [e.episode_id for e in episodes if split == "all" or e.split == split]
        cell = {}
        for m in methods:
            mine = [i for i in ids if (m, i) in outcome]
            k = sum(outcome[(m, i)] for i in mine)
            low, high = success_interval(k, len(mine))
            row = {"episodes": len(mine), "successes": k, "success": k / len(mine) if mine else float("nan"),
                   "interval_95": [low, high]}
            if m != reference:
                shared = [i for i in mine if (reference, i) in outcome]
                only_m = sum(outcome[(m, i)] and not outcome[(reference, i)] for i in shared)
                only_ref = sum(outcome[(reference, i)] and not outcome[(m, i)] for i in shared)
                k_ref = sum(outcome[(reference, i)] for i in shared)
                k_m = sum(outcome[(m, i)] for i in shared)
                row |= {"against": reference, "shared_episodes": len(shared), "only_this": only_m,
                        "only_reference": only_ref, "mcnemar_p": mcnemar_exact(only_m, only_ref),
                        "fisher_p": fisher_exact(k_m, len(shared), k_ref, len(shared))}
            cell[m] = row
        out[split] = cell
    return out


def _p(p: float) -> str:
    """A p-value as text: three significant digits (a table's floats show two decimals)."""
    return f"{p:.3g}"


def table(comparison: dict, split: str) -> Table:
    """The comparison of one split (or "all") as a table: SR with its interval, and the tests."""
    rows = []
    for m, r in comparison[split].items():
        low, high = r["interval_95"]
        tests = ((str(r["only_this"]), str(r["only_reference"]), _p(r["mcnemar_p"]), _p(r["fisher_p"]))
                 if "against" in r else ("", "", "", ""))
        rows.append((m, str(r["episodes"]), 100 * r["success"], 100 * low, 100 * high, *tests))
    reference = next((r["against"] for r in comparison[split].values() if "against" in r), "")
    cols = (Column("method", "Method"), Column("episodes", "Episodes"), Column("sr", "SR %"),
            Column("low", "95% low"), Column("high", "95% high"), Column("only", "Only this"),
            Column("only_ref", "Only ref."), Column("mcnemar", "McNemar p"), Column("fisher", "Fisher p"))
    where = "all cities" if split == "all" else f"{split} cities"
    return Table(cols, tuple(rows), caption=(
        f"Closed loop, {where}: success rate with its exact (Clopper-Pearson) 95% interval; against {reference} "
        "on the same episodes, the episodes only this method / only the reference succeeded on, McNemar's exact "
        "test on those, and Fisher's exact test on the success counts (two-sided p)"))
