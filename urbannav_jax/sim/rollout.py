"""One episode in closed loop: observe at 1 Hz, act, integrate the unicycle between observations
with collision checks, and judge the stop.

Outcomes: ``success`` (stopped within ``success_radius_m`` of the landmark with it within
``facing_deg`` of the view axis and on its street side), ``wrong_stop`` (stopped elsewhere),
``building`` / ``pedestrian`` (a collision ends the episode), ``timeout``.

Turns: at each corner where the route turns, the one choice the instruction settles, whether the
agent, still on the route, got there (``turns_reached``) and went the route's way
(``turns_taken``). Success needs every turn, no collision and the right stop; the turns alone tell
a policy that reads the instruction from one that guesses, whatever ends its episode later. A turn
is in sight when the goal is visible from the route in the last ``walks.LOOKAHEAD`` metres before
the corner, looking along it: where the walkers choose their goals from. Elsewhere no view shows
the way, and only the in-sight turns (``sighted_*``) can reward reading the instruction.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from urbannav_jax.runtime.controller import Command
from urbannav_jax.sim import world
from urbannav_jax.sim.agents import (
    OracleDriver,
    PolicyDriver,
    SimConfig,
    arclength,
    points_at,
    project_onto,
    render_pixels,
)
from urbannav_jax.sim.episodes import Episode, city
from urbannav_jax.synth import walks
from urbannav_jax.synth.build import Encoders
from urbannav_jax.synth.render import in_view, landmark_visibility

OUTCOMES = ("success", "wrong_stop", "building", "pedestrian", "timeout")


@dataclass(frozen=True)
class EpisodeResult:
    episode_id: str
    method: str
    outcome: str
    path_m: float
    shortest_m: float
    final_distance_m: float  # agent to landmark at the end
    steps: int  # 1 Hz observations made
    path: np.ndarray  # (K, 2) the agent's positions at every substep
    # came within the success radius of the landmark at some point, stopped there or not: whether
    # the route was found, apart from where the agent stopped
    reached: bool = False
    turns_reached: int = 0  # the route's turns the agent came to while on the route
    turns_taken: int = 0  # ... and followed
    sighted_turns_reached: int = 0  # the same over the turns in sight of the goal
    sighted_turns_taken: int = 0
    # the policy's decisions on the approach to the turns in sight (``approach_sides``), and those
    # whose predicted path bends to the turn's side
    approach_steps: int = 0
    approach_right: int = 0

    @property
    def success(self) -> bool:
        return self.outcome == "success"

    @property
    def collision(self) -> bool:
        return self.outcome in ("building", "pedestrian")

    @property
    def spl(self) -> float:
        return spl(self.success, self.shortest_m, self.path_m)


def spl(success: bool, shortest_m: float, path_m: float) -> float:
    """Success weighted by path length: ``S * l / max(p, l)``."""
    return float(success) * shortest_m / max(path_m, shortest_m) if shortest_m > 0 else float(success)


TURN_DEG = 45.0  # a route vertex where the heading changes this much is a turn
ON_ROUTE_M = 3.0  # farther from the route than this, the agent has left it (a sidewalk and a half)
AT_TURN_M = 3.0  # this close before the corner (along the route), the agent has come to the turn
PAST_TURN_M = 2.0  # this far along the outgoing street, it has taken it: straight on never gets there
LAST_LEG_M = 6.0  # a turn this close to the route's end is not scored: the stop there is (success radius)
# The approach to a turn, metres before its corner along the route: where the walkers' decision
# windows lie (the path bends within the horizon). Closer, an agent that went straight on still
# projects onto the corner.
APPROACH_M = (8.0, 1.0)


def turn_vertices(route: np.ndarray) -> np.ndarray:
    """Indices of the route's inner vertices where its heading changes by at least TURN_DEG,
    at least LAST_LEG_M of route before its end."""
    seg = np.diff(route, axis=0)
    seg = seg / np.maximum(np.linalg.norm(seg, axis=1, keepdims=True), 1e-12)
    cos = (seg[:-1] * seg[1:]).sum(1)
    v = np.flatnonzero(cos < math.cos(math.radians(TURN_DEG))) + 1
    s_V = arclength(route)
    return v[s_V[-1] - s_V[v] >= LAST_LEG_M]


def turns_in_sight(c, route: np.ndarray, goal: int) -> np.ndarray:
    """(T,) bool over ``turn_vertices(route)``: the goal is visible from the route in the last
    ``walks.LOOKAHEAD`` metres before the corner, looking along the route."""
    out = []
    for j in turn_vertices(route):
        d = route[j] - route[j - 1]
        length = float(np.linalg.norm(d))
        u = d / max(length, 1e-12)
        back = np.arange(0.0, min(walks.LOOKAHEAD, length), 1.0)
        yaw = np.full(len(back), math.atan2(u[0], u[1]))
        out.append(bool((landmark_visibility(c, route[j] - back[:, None] * u, yaw, np.array([goal])) > 0.5).any()))
    return np.asarray(out, dtype=bool)


def turns(route: np.ndarray, path: np.ndarray, in_sight: np.ndarray | None = None,
          sample_m: float = 0.5) -> tuple[int, int, int, int]:
    """(reached, taken, reached in sight, taken in sight) over the route's turns for the agent's
    ``path`` (K, 2), followed until it first leaves the route; ``in_sight`` from ``turns_in_sight``."""
    corners = turn_vertices(route)
    if not len(corners) or len(path) < 2:
        return 0, 0, 0, 0
    s_V = arclength(route)
    step = np.linalg.norm(np.diff(path, axis=0), axis=1)
    keep = np.r_[0, np.flatnonzero(np.diff(np.floor(np.cumsum(step) / sample_m)) > 0) + 1]
    best, s = 0.0, 0.0
    for xz in path[keep]:
        s = float(project_onto(route, s_V, xz[None], np.array([s]), window=3.0 * sample_m + 3.0)[0])
        if np.linalg.norm(points_at(route, s_V, np.array([s]))[0][0] - xz) > ON_ROUTE_M:
            break
        best = max(best, s)
    at = s_V[corners]
    came, took = best >= at - AT_TURN_M, best >= at + PAST_TURN_M
    sight = np.zeros(len(corners), bool) if in_sight is None else np.asarray(in_sight, bool)
    return int(came.sum()), int(took.sum()), int((came & sight).sum()), int((took & sight).sum())


def approach_sides(route: np.ndarray, positions: list[np.ndarray], plans: list[np.ndarray],
                   in_sight: np.ndarray) -> tuple[int, int]:
    """(decisions on the approach to the turns in sight, those whose plan bends the turn's way).

    ``positions`` (xz) and ``plans`` ((P, 2) egocentric waypoints, x to the right) of every policy
    decision, in order, followed until the agent first leaves the route. A decision counts when
    the agent is ``APPROACH_M`` before an in-sight corner; its plan bends the turn's way when its
    last waypoint lies on that side. This reads the instruction where it decides the path, from
    the agent's own states, whether or not the controller then makes the turn."""
    corners = turn_vertices(route)[np.asarray(in_sight, bool)] if len(in_sight) else np.zeros(0, np.int64)
    if not len(corners):
        return 0, 0
    s_V = arclength(route)
    a, b = route[corners] - route[corners - 1], route[corners + 1] - route[corners]
    right = b[:, 0] * a[:, 1] - b[:, 1] * a[:, 0] > 0  # the outgoing street lies to the right of travel
    far, near = APPROACH_M
    steps = hits = 0
    s = 0.0
    for xz, plan in zip(positions, plans, strict=True):
        s = float(project_onto(route, s_V, np.asarray(xz)[None], np.array([s]))[0])
        if np.linalg.norm(points_at(route, s_V, np.array([s]))[0][0] - xz) > ON_ROUTE_M:
            break
        d = s_V[corners] - s
        here = (d > near) & (d <= far)
        lateral = float(np.asarray(plan)[-1, 0])
        steps += int(here.sum())
        hits += int((here & np.where(right, lateral > 0, lateral < 0)).sum())
    return steps, hits


def time_limit_steps(ep: Episode, sim: SimConfig) -> int:
    return int(math.ceil((sim.time_factor * ep.shortest_m / sim.step_length_m + sim.time_slack_s) * sim.obs_hz))


def at_goal(c, ep: Episode, xz: np.ndarray, psi: float, sim: SimConfig) -> bool:
    close = float(np.linalg.norm(xz - ep.goal_xz)) <= sim.success_radius_m
    facing = bool(in_view(c, xz[None], np.array([psi]), np.array([ep.goal]),
                          max_bearing=np.deg2rad(sim.facing_deg))[0, 0])
    return close and facing


def feature_noise(synth_noise: float, ep: Episode, sim: SimConfig) -> float:
    return sim.night_feature_noise if ep.condition == "night" else synth_noise


def warm_up_poses(ep: Episode, sim: SimConfig, context: int) -> list[tuple[np.ndarray, float, float]]:
    """The ``context - 1`` poses (xz, psi, time) of the straight walk at ``step_length_m`` per
    second that led to the start: the walker arrives at the start already walking, as in every
    training window. Times are negative (seconds before the start)."""
    d = np.array([np.sin(ep.start_psi), np.cos(ep.start_psi)])
    return [(ep.start_xz - k * sim.step_length_m * d, float(ep.start_psi), -float(k) / sim.obs_hz)
            for k in range(context - 1, 0, -1)]


def _warm_up(driver: PolicyDriver, c, ep: Episode, enc: Encoders, rng, noise: float, sim: SimConfig) -> None:
    poses = warm_up_poses(ep, sim, driver.nav.config.context)
    feats = [world.observe(enc, c, xz, psi, ep.clock + t, rng, noise) for xz, psi, t in poses]
    odo = [world.to_pose2d(xz, psi) for xz, psi, _ in poses]
    px = [None if driver.image_size is None else render_pixels(c, xz, psi, ep.clock + t, driver.image_size)
          for xz, psi, t in poses]
    driver.warm_up(feats, odo, px)


def _pedestrian_collision(c, xz: np.ndarray, psi: float, command: Command, clock: float, sim: SimConfig) -> bool:
    """Whether a pedestrian contact at this substep ends the episode (``SimConfig.pedestrian_collisions``)."""
    if sim.pedestrian_collisions == "none":
        return False
    k = world.hit_pedestrian(c, xz, clock, 2 * sim.body_radius_m)
    if k < 0:
        return False
    if sim.pedestrian_collisions == "any":
        return True
    ped = c.pedestrians.positions(np.array([clock]))[0, k]
    ahead = (ped - xz) @ np.array([math.sin(psi), math.cos(psi)])
    return abs(float(command.linear)) >= sim.at_fault_speed and ahead > 0.0


def run_episode(ep: Episode, method: str, driver: PolicyDriver | OracleDriver, enc: Encoders, synth_cfg,
                sim: SimConfig, seed: int, on_step: Callable | None = None) -> EpisodeResult:
    """Drive ``driver`` through ``ep``; observation noise from ``(seed, episode id)``, so every
    method sees the same noise sequence at the same step. ``on_step(xz, psi, clock, driver)`` is
    called after each policy decision that does not stop (``urbannav dagger`` records the states)."""
    c = city(synth_cfg, ep.split, ep.city_index)
    rng = np.random.default_rng(np.random.SeedSequence([seed, *map(ord, ep.episode_id)]))
    noise = feature_noise(synth_cfg.feature_noise, ep, sim)
    xz, psi, t = ep.start_xz.astype(np.float64), float(ep.start_psi), 0.0
    dt = 1.0 / (sim.obs_hz * sim.substeps)
    path, length = [xz.copy()], 0.0
    outcome = "timeout"
    limit = time_limit_steps(ep, sim)
    if isinstance(driver, PolicyDriver):
        _warm_up(driver, c, ep, enc, rng, noise, sim)
    steps = 0
    positions, plans = [], []  # the policy's decisions, for approach_sides
    while steps < limit:
        steps += 1
        clock = ep.clock + t
        if isinstance(driver, OracleDriver):
            command, stopped = Command(0.0, 0.0), False
        else:
            feat = world.observe(enc, c, xz, psi, clock, rng, noise)
            px = None if driver.image_size is None else render_pixels(c, xz, psi, clock, driver.image_size)
            command, stopped, _ = driver.act(feat, world.to_pose2d(xz, psi), px)
            if driver.plan is not None and not stopped:
                positions.append(xz.copy())
                plans.append(driver.plan)
            if on_step is not None and not stopped:
                on_step(xz, psi, clock, driver)
        if stopped:
            outcome = "success" if at_goal(c, ep, xz, psi, sim) else "wrong_stop"
            break
        hit = None
        for _ in range(sim.substeps):
            if isinstance(driver, OracleDriver):  # the oracle steers at the substep rate
                command, stopped = driver.act(xz, psi, ep.clock + t)
                if stopped:
                    break
            new_xz, psi = world.unicycle(xz, psi, command, dt)
            length += float(np.linalg.norm(new_xz - xz))
            xz, t = new_xz, t + dt
            path.append(xz.copy())
            if world.hits_building(c, xz, sim.body_radius_m):
                hit = "building"
            elif _pedestrian_collision(c, xz, psi, command, ep.clock + t, sim):
                hit = "pedestrian"
            if hit:
                break
        if hit:
            outcome = hit
            break
        if stopped:  # the oracle's stop
            outcome = "success" if at_goal(c, ep, xz, psi, sim) else "wrong_stop"
            break
    path = np.asarray(path)
    reached = bool(np.linalg.norm(path - ep.goal_xz, axis=1).min() <= sim.success_radius_m)
    sight = turns_in_sight(c, ep.route, ep.goal)
    return EpisodeResult(ep.episode_id, method, outcome, length, ep.shortest_m,
                         float(np.linalg.norm(xz - ep.goal_xz)), steps, path, reached,
                         *turns(ep.route, path, sight), *approach_sides(ep.route, positions, plans, sight))
