"""Closed-loop metrics and their tables: success rate, SPL and collision rate per method, by
condition (Normal / Noisy / Obstructed / Night, the layout of the paper's closed-loop tables) and
by the number of intersection decisions on the route (0, 1, 2+)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from urbannav_jax.sim.episodes import BUCKETS, CONDITIONS, Episode
from urbannav_jax.sim.rollout import EpisodeResult
from urbannav_jax.tables import Column, Table


@dataclass(frozen=True)
class Score:
    episodes: int
    success: float  # rate in [0, 1]
    spl: float
    collision: float
    reached: float  # came within the success radius of the landmark, stopped there or not
    turns: float = float("nan")  # share of the route turns come to that were taken (rollout.turns)
    turns_reached: int = 0
    sighted_turns: float = float("nan")  # the same over the turns in sight of the goal
    sighted_turns_reached: int = 0
    approach_side: float = float("nan")  # share of the approach decisions planned the turn's way
    approach_steps: int = 0

    def to_json(self) -> dict:
        return {"episodes": self.episodes, "success": self.success, "spl": self.spl, "collision": self.collision,
                "reached": self.reached, "turns": self.turns, "turns_reached": self.turns_reached,
                "sighted_turns": self.sighted_turns, "sighted_turns_reached": self.sighted_turns_reached,
                "approach_side": self.approach_side, "approach_steps": self.approach_steps}


def _share(results: Sequence[EpisodeResult], prefix: str) -> tuple[float, int]:
    came = sum(getattr(r, f"{prefix}turns_reached") for r in results)
    return (sum(getattr(r, f"{prefix}turns_taken") for r in results) / came if came else float("nan")), came


def _approach(results: Sequence[EpisodeResult]) -> tuple[float, int]:
    n = sum(r.approach_steps for r in results)
    return (sum(r.approach_right for r in results) / n if n else float("nan")), n


def score(results: Sequence[EpisodeResult]) -> Score:
    if not results:
        return Score(0, float("nan"), float("nan"), float("nan"), float("nan"))
    return Score(len(results), *(float(np.mean([getattr(r, k) for r in results]))
                                 for k in ("success", "spl", "collision", "reached")),
                 *_share(results, ""), *_share(results, "sighted_"), *_approach(results))


def breakdown(episodes: Sequence[Episode], results: Sequence[EpisodeResult]) -> dict:
    """{method: {split: {condition | "all": {bucket | "all": Score}}}}."""
    by_id = {e.episode_id: e for e in episodes}
    out: dict = {}
    for method in dict.fromkeys(r.method for r in results):
        rs = [r for r in results if r.method == method]
        out[method] = {}
        for split in dict.fromkeys(by_id[r.episode_id].split for r in rs):
            cell: dict = {}
            for cond in (*CONDITIONS, "all"):
                sub = [r for r in rs if by_id[r.episode_id].split == split
                       and (cond == "all" or by_id[r.episode_id].condition == cond)]
                if not sub:
                    continue
                cell[cond] = {b: score([r for r in sub if by_id[r.episode_id].bucket == b]) for b in BUCKETS}
                cell[cond]["all"] = score(sub)
            out[method][split] = cell
    return out


def _pct(x: float) -> float:
    return round(100.0 * x, 1) if np.isfinite(x) else float("nan")


def conditions_table(bd: dict, split: str) -> Table:
    """Rows: methods; column groups: conditions, each SR / SPL / collision in percent."""
    conds = [c for c in CONDITIONS if any(c in bd[m].get(split, {}) for m in bd)]
    cols = [Column("method", "method")]
    for c in conds:
        cols += [Column(f"{c}_sr", "SR", c.capitalize()), Column(f"{c}_spl", "SPL", c.capitalize()),
                 Column(f"{c}_coll", "Coll", c.capitalize())]
    rows = []
    for m in bd:
        cells: list = [m]
        for c in conds:
            s = bd[m].get(split, {}).get(c, {}).get("all")
            cells += [float("nan")] * 3 if s is None else [_pct(s.success), _pct(s.spl), _pct(s.collision)]
        rows.append(tuple(cells))
    n = {c: next((bd[m][split][c]["all"].episodes for m in bd if c in bd[m].get(split, {})), 0) for c in conds}
    return Table(tuple(cols), tuple(rows), caption=f"Closed loop, {split} cities: success rate (SR), SPL and "
                 f"collision rate, percent; episodes per condition {n}")


def decisions_table(bd: dict, split: str) -> Table:
    """Rows: methods; column groups: decision buckets over all conditions, SR / SPL / Reach / n,
    then the route turns over all episodes: the share taken of those come to, and how many."""
    cols = [Column("method", "method")]
    for b in (*BUCKETS, "all"):
        cols += [Column(f"d{b}_sr", "SR", f"{b} decisions"), Column(f"d{b}_spl", "SPL", f"{b} decisions"),
                 Column(f"d{b}_reach", "Reach", f"{b} decisions"), Column(f"d{b}_n", "n", f"{b} decisions")]
    cols += [Column("turns_taken", "taken", "turns"), Column("turns_n", "n", "turns"),
             Column("sighted_taken", "taken", "turns in sight"), Column("sighted_n", "n", "turns in sight"),
             Column("approach_side", "side", "approach"), Column("approach_n", "n", "approach")]
    rows = []
    for m in bd:
        cells: list = [m]
        for b in (*BUCKETS, "all"):
            s = bd[m].get(split, {}).get("all", {}).get(b)
            cells += [float("nan")] * 4 if s is None else [_pct(s.success), _pct(s.spl), _pct(s.reached),
                                                           float(s.episodes)]
        s = bd[m].get(split, {}).get("all", {}).get("all")
        cells += [float("nan")] * 6 if s is None else [_pct(s.turns), float(s.turns_reached),
                                                       _pct(s.sighted_turns), float(s.sighted_turns_reached),
                                                       _pct(s.approach_side), float(s.approach_steps)]
        rows.append(tuple(cells))
    return Table(tuple(cols), tuple(rows), caption=f"Closed loop, {split} cities, all conditions, by the "
                 "number of intersection decisions on the route: SR, SPL and Reach (came within the success "
                 "radius of the landmark, stopped there or not) in percent, n episodes; turns: of the corners "
                 "where the route turns that the agent came to on the route, the percent it turned the route's "
                 "way, and their number; the same over the turns in sight (the goal visible on the approach); "
                 "approach: of the policy's decisions 8 to 1 m before a turn in sight, the percent whose "
                 "planned path bends the turn's way, and their number")


def to_json(bd: dict) -> dict:
    return {m: {sp: {c: {b: s.to_json() for b, s in cell.items()} for c, cell in conds.items()}
                for sp, conds in splits.items()} for m, splits in bd.items()}
