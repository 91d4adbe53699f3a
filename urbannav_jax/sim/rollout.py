"""One episode in closed loop: observe at 1 Hz, act, integrate the unicycle between observations
with collision checks, and judge the stop.

Outcomes: ``success`` (stopped within ``success_radius_m`` of the landmark with it within
``facing_deg`` of the view axis and on its street side), ``wrong_stop`` (stopped elsewhere),
``building`` / ``pedestrian`` (a collision ends the episode), ``timeout``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from urbannav_jax.runtime.controller import Command
from urbannav_jax.sim import world
from urbannav_jax.sim.agents import OracleDriver, PolicyDriver, SimConfig, render_pixels
from urbannav_jax.sim.episodes import Episode, city
from urbannav_jax.synth.build import Encoders
from urbannav_jax.synth.render import in_view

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
                sim: SimConfig, seed: int) -> EpisodeResult:
    """Drive ``driver`` through ``ep``; observation noise from ``(seed, episode id)``, so every
    method sees the same noise sequence at the same step."""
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
    while steps < limit:
        steps += 1
        clock = ep.clock + t
        if isinstance(driver, OracleDriver):
            command, stopped = Command(0.0, 0.0), False
        else:
            feat = world.observe(enc, c, xz, psi, clock, rng, noise)
            px = None if driver.image_size is None else render_pixels(c, xz, psi, clock, driver.image_size)
            command, stopped, _ = driver.act(feat, world.to_pose2d(xz, psi), px)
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
    return EpisodeResult(ep.episode_id, method, outcome, length, ep.shortest_m,
                         float(np.linalg.norm(xz - ep.goal_xz)), steps, path, reached)
