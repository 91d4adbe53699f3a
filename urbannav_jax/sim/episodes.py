"""Closed-loop episodes: a start on a sidewalk, a named landmark 20-80 m of route away, the route
planned on the sidewalk graph, and the instruction the benchmark's generator writes for it.

Splits: ``seen`` episodes are in the benchmark's training cities (``train`` / ``test_seen``
cities of ``synth.build``), ``unseen`` in its test cities (``test_unseen``). Conditions:

- ``normal``: the goal is visible from the start pose, the instruction is clean;
- ``noisy``: as normal, with the benchmark's noisy instructions (a wrong attribute and/or fillers);
- ``obstructed``: the goal is out of view at the start (behind a corner, across a block);
- ``night``: as normal, with stronger observation noise (``SimConfig.night_feature_noise``).

Each episode records its number of intersection decisions: the distinct intersections its route
passes through (at each one the walker chooses straight, left, right or crossing). Episodes are
drawn with the decision buckets 0 / 1 / 2+ in turn, so every bucket is represented, from
``SeedSequence(seed, spawn_key=(split, condition, i))``: an episode depends only on its key.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from urbannav_jax.config import SynthConfig
from urbannav_jax.synth import build, language, render, walks
from urbannav_jax.synth.city import City

SPLITS = ("seen", "unseen")
CONDITIONS = ("normal", "noisy", "obstructed", "night")
BUCKETS = ("0", "1", "2+")
ROUTE_M = (20.0, 80.0)  # route length range of an episode, metres
_ATTEMPTS = 400
START_CLEARANCE_M = 4.0  # no pedestrian this close to the start at t = 0


@dataclass(frozen=True)
class Episode:
    episode_id: str
    split: str  # "seen" | "unseen"
    condition: str
    city_index: int  # city number within the benchmark split below
    city_split: str  # the synth.build split whose cities these are ("train" or "test_unseen")
    start_xz: np.ndarray  # (2,)
    start_psi: float
    clock: float  # city clock at t = 0 (pedestrians move on it)
    goal: int  # landmark index
    goal_xz: np.ndarray  # (2,) the landmark's position
    route: np.ndarray  # (V, 2) planned sidewalk polyline, start first, the point abreast the goal last
    shortest_m: float  # the route's length
    decisions: int
    instruction: str
    goal_visible_at_start: bool

    @property
    def bucket(self) -> str:
        return bucket_of(self.decisions)


def bucket_of(decisions: int) -> str:
    return "0" if decisions == 0 else "1" if decisions == 1 else "2+"


def city_split_of(split: str) -> str:
    if split not in SPLITS:
        raise ValueError(f"split {split!r}: expected one of {', '.join(SPLITS)}")
    return "train" if split == "seen" else "test_unseen"


def num_cities(cfg: SynthConfig, split: str) -> int:
    return cfg.train_cities if split == "seen" else cfg.test_unseen_cities


@functools.lru_cache(maxsize=32)
def city(cfg: SynthConfig, split: str, index: int) -> City:
    return build.split_city(city_split_of(split), cfg, index)


def polyline_length(p: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def abreast_point(c: City, g: int) -> np.ndarray:
    """The point of the walking line (sidewalk middle) abreast landmark ``g``."""
    lm = c.landmarks
    p, q = c.edges[lm.edge[g]]
    t = (c.nodes[q] - c.nodes[p]) / c.edge_len[lm.edge[g]]
    return c.nodes[p] + t * lm.along[g]


def _intersection(c: City, xz: np.ndarray) -> tuple[int, int]:
    return int(np.argmin(np.abs(c.xs - xz[0]))), int(np.argmin(np.abs(c.zs - xz[1])))


def _routes(c: City, a: int, b: int, start: np.ndarray, frac: float) -> list[tuple[int, np.ndarray, int]]:
    """(landmark, route polyline, decisions) for every landmark reachable from ``start`` (on edge
    a -> b, facing b) without turning back, within the route length range."""
    lm = c.landmarks
    cost, entry, exit_, _, first = walks._goal_options(c, a, b, start)
    out = []
    e = c.edge_between(a, b)
    length = float(c.edge_len[e])
    here = frac * length  # metres from a
    ahead_on_edge = np.flatnonzero(lm.edge == e)
    for g in ahead_on_edge:  # same edge: along is measured from edges[e, 0]
        along = lm.along[g] if c.edges[e, 0] == a else length - lm.along[g]
        if along - here >= ROUTE_M[0]:
            route = np.stack([start, abreast_point(c, g)])
            if polyline_length(route) <= ROUTE_M[1]:
                out.append((int(g), route, 0))
    rough = cost + float(np.linalg.norm(c.nodes[b] - start))
    for g in np.flatnonzero(np.isfinite(cost) & (rough <= ROUTE_M[1] + 20.0) & (rough >= ROUTE_M[0] - 20.0)):
        en = int(entry[g])
        nodes = [b] if en == b else [b] + c.route(int(first[en]), en)
        if len(set(nodes)) < len(nodes):  # comes back through a corner: a U-turn, not a walk
            continue
        route = np.concatenate([start[None], c.nodes[nodes], abreast_point(c, g)[None]])
        n = polyline_length(route)
        if ROUTE_M[0] <= n <= ROUTE_M[1]:
            out.append((int(g), route, len({_intersection(c, c.nodes[v]) for v in nodes})))
    return out


def draw_episode(cfg: SynthConfig, split: str, condition: str, i: int, seed: int) -> Episode:
    """Episode number ``i`` of (split, condition) for this seed (see the module docstring)."""
    if condition not in CONDITIONS:
        raise ValueError(f"condition {condition!r}: expected one of {', '.join(CONDITIONS)}")
    rng = np.random.default_rng(np.random.SeedSequence(
        seed, spawn_key=(SPLITS.index(split), CONDITIONS.index(condition), i)))
    want_bucket = BUCKETS[i % len(BUCKETS)]
    want_visible = condition != "obstructed"
    for attempt in range(_ATTEMPTS):
        k = int(rng.integers(0, num_cities(cfg, split)))
        c = city(cfg, split, k)
        e = int(rng.integers(0, c.num_faces))
        a, b = (int(v) for v in c.edges[e])
        if rng.random() < 0.5:
            a, b = b, a
        frac = float(rng.uniform(0.1, 0.9))
        start = c.nodes[a] + frac * (c.nodes[b] - c.nodes[a])
        d = c.nodes[b] - c.nodes[a]
        psi = float(np.arctan2(d[0], d[1]))
        options = _routes(c, a, b, start, frac)
        if not options:
            continue
        goals = np.array([g for g, _, _ in options])
        vis = render.landmark_visibility(c, start[None], np.array([psi]), goals)[0] > 0.5
        # Late attempts accept any bucket: a tiny city may lack long routes.
        fits = [j for j, (g, _, n) in enumerate(options)
                if vis[j] == want_visible and (bucket_of(n) == want_bucket or attempt > _ATTEMPTS // 2)]
        if not fits:
            continue
        g, route, n = options[fits[int(rng.integers(0, len(fits)))]]
        clock = float(rng.uniform(0, 10_000))
        peds = c.pedestrians.positions(np.array([clock]))[0]
        if len(peds) and np.linalg.norm(peds - start, axis=1).min() < START_CLEARANCE_M:
            continue  # nobody stands on the start
        text = language.instruction(c, g, rng, noisy=condition == "noisy")
        return Episode(
            episode_id=f"{split}_{condition}_{i:04d}", split=split, condition=condition, city_index=k,
            city_split=city_split_of(split), start_xz=start, start_psi=psi,
            clock=clock, goal=g, goal_xz=c.landmarks.xz[g].copy(), route=route,
            shortest_m=polyline_length(route), decisions=n, instruction=text,
            goal_visible_at_start=bool(vis[[j for j, o in enumerate(options) if o[0] == g][0]]))
    raise RuntimeError(f"no {condition} episode found in the {split} cities after {_ATTEMPTS} tries "
                       f"(synth config too small?)")


def episode_set(cfg: SynthConfig, split: str, condition: str, n: int, seed: int) -> list[Episode]:
    """The fixed, seeded set of ``n`` episodes of one split and condition."""
    return [draw_episode(cfg, split, condition, i, seed) for i in range(n)]
