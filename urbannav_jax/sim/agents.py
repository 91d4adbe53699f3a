"""Who drives: the trained policy of a run directory (through the runtime Navigator), a
random-instruction variant of it, and a scripted oracle that follows the planned route.

Rates and units (docs/REFERENCE.md, "Deployment" and "Sampler"): the policy was trained on 1 Hz
frames with waypoints in units of the walk's mean 1 Hz step, so the simulator observes at 1 Hz
and the Navigator multiplies waypoints by ``SimConfig.step_length_m`` (the benchmark walkers'
typical 1.2-1.5 m/s, i.e. metres per 1 Hz step). The Navigator's atan2 rule turns by the
waypoint's bearing per ``dt``; the heading change that reaches a point on an arc is twice its
bearing, so the target is waypoint 1 (2 s ahead) with ``dt_s = 1`` s, and the linear speed is
clipped to the walkers' speed (``max_v``).
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from urbannav_jax.config import Config
from urbannav_jax.models import policy as policy_lib
from urbannav_jax.runtime import bundle
from urbannav_jax.runtime.bundle import PolicySpec, TensorSpec
from urbannav_jax.runtime.controller import Command
from urbannav_jax.runtime.navigator import Navigator, NavigatorConfig
from urbannav_jax.sim.episodes import Episode
from urbannav_jax.synth import picture


@dataclass(frozen=True)
class SimConfig:
    """Every constant of the closed loop (see the module docstrings for why these values)."""

    obs_hz: float = 1.0  # the benchmark's frame rate: one observation and one policy call per second
    substeps: int = 10  # unicycle integration / collision checks per observation period
    step_length_m: float = 1.3  # metres per waypoint step unit (the walkers' mean 1 Hz step)
    max_v: float = 1.4  # m/s, about the walkers' mean speed (1.2-1.5 m/s)
    max_w: float = 0.8  # rad/s
    waypoint_index: int = 1
    arrival_threshold: float = 0.5
    arrival_steps: int = 2  # consecutive 1 Hz steps above the threshold before stopping
    success_radius_m: float = 6.0  # the benchmark's goal radius
    facing_deg: float = 60.0  # the landmark within this bearing of the view axis (the camera's half FoV)
    body_radius_m: float = 0.25  # the agent's and every pedestrian's
    time_factor: float = 2.0  # time limit = time_factor * shortest / step_length + time_slack_s
    time_slack_s: float = 15.0
    night_feature_noise: float = 0.5  # observation noise std at night (the benchmark's is 0.1)
    oracle_stop_before_m: float = 3.0  # the oracle stops this far before the point abreast the goal
    # After the Navigator's arrival rule fires, drive on for the rest of the label's horizon before
    # stopping: an "arrived" training window ends 9 s (pred + 1 frames) before the goal frame.
    finish_horizon: bool = True
    pedestrians_collide: bool = True  # False: pedestrians are drawn and seen but never end an episode


# ----------------------------------------------------------------------------- the run's policy


class RunPolicy:
    """A run directory's policy behind the bundle contract the Navigator reads (``spec``,
    ``__call__(**inputs) -> dict``), on the params in ``params.safetensors``: no export needed.
    ``text_blind`` zeroes the text feature, as the training-side text-blind control does."""

    def __init__(self, cfg: Config, variables: dict, d_v: int, d_t: int, *, text_blind: bool):
        self.cfg, self.text_blind = cfg, text_blind
        self.variables = jax.device_put(variables)
        c = cfg.sampler.context
        inputs = [TensorSpec(bundle.OBS_FEATURES, (bundle.BATCH, c, d_v), "float32", "feature"),
                  TensorSpec(bundle.TEXT_FEATURE, (bundle.BATCH, d_t), "float32", "feature"),
                  TensorSpec(bundle.PAST_POSES, (bundle.BATCH, c, 2), "float32", "step")]
        self.reads_pixels = policy_lib.reads_pixels(cfg.model)
        if self.reads_pixels:
            s = cfg.model.image_size
            inputs.append(TensorSpec(bundle.IMAGE, (bundle.BATCH, s, s, 3), "uint8", "pixel"))
        outputs = [TensorSpec(bundle.WAYPOINTS, (bundle.BATCH, cfg.sampler.pred, 2), "float32", "step"),
                   TensorSpec(bundle.HEADINGS, (bundle.BATCH, cfg.sampler.pred), "float32", "rad"),
                   TensorSpec(bundle.ARRIVAL_PROB, (bundle.BATCH,), "float32", "probability")]
        self.spec = PolicySpec(tuple(inputs), tuple(outputs))
        self._fn = _jitted(cfg.model, text_blind)

    def __call__(self, **inputs: np.ndarray) -> dict[str, np.ndarray]:
        image = inputs.get(bundle.IMAGE)
        wp, heading, prob = self._fn(self.variables, inputs[bundle.OBS_FEATURES], inputs[bundle.TEXT_FEATURE],
                                     inputs[bundle.PAST_POSES], image)
        return {bundle.WAYPOINTS: np.asarray(wp), bundle.HEADINGS: np.asarray(heading),
                bundle.ARRIVAL_PROB: np.asarray(prob)}


@functools.cache
def _jitted(model_cfg, text_blind: bool):
    def run(variables, obs, text, past, image):
        text = jnp.zeros_like(text) if text_blind else text
        out = policy_lib.forward(variables, obs, text, past, model_cfg, train=False, image=image)
        if out.orientation is not None:
            heading = jnp.arctan2(out.orientation[..., 0], out.orientation[..., 1])
        else:  # no orientation head: the direction of each predicted step
            d = jnp.diff(out.waypoints, axis=1, prepend=jnp.zeros_like(out.waypoints[:, :1]))
            heading = jnp.arctan2(d[..., 0], d[..., 1])
        return out.waypoints, heading, jax.nn.sigmoid(out.arrival_logit)

    return jax.jit(run)


def navigator_config(sim: SimConfig, context: int) -> NavigatorConfig:
    return NavigatorConfig(waypoint_index=sim.waypoint_index, dt_s=1.0 / sim.obs_hz, max_v=sim.max_v,
                           max_w=sim.max_w, step_length_m=sim.step_length_m, context=context,
                           arrival_threshold=sim.arrival_threshold, arrival_steps=sim.arrival_steps,
                           poses="odometry")


class PolicyDriver:
    """One method's driver for one episode: a fresh Navigator, the instruction's text feature."""

    def __init__(self, policy: RunPolicy, sim: SimConfig, text_feature: np.ndarray, image_size: int | None):
        # The Navigator itself never stops (arrival_steps out of reach); act() applies its rule.
        cfg = dataclasses.replace(navigator_config(sim, policy.cfg.sampler.context), arrival_steps=1 << 30)
        self.nav = Navigator(policy, cfg)
        self.arrival_steps = sim.arrival_steps
        # steps to drive on once the arrival rule fires (None: not fired yet)
        self.horizon = policy.cfg.sampler.pred + 1 - sim.arrival_steps if sim.finish_horizon else 0
        self.countdown: int | None = None
        self.text = text_feature
        self.nav.set_goal(text_feature)
        self.image_size = image_size

    def warm_up(self, features: list[np.ndarray], odometry: list, pixels: list) -> None:
        """Fill the Navigator's context with the walk that led to the start (as every training
        window has 8 walking frames), then start the arrival state over (``set_goal``)."""
        for f, o, p in zip(features, odometry, pixels):
            self.nav.step(feature=f, odometry=o, pixels=p)
        self.nav.set_goal(self.text)

    def act(self, feature: np.ndarray, odometry, pixels: np.ndarray | None):
        """(command, stopped, arrival probability) of one 1 Hz step. The Navigator's arrival rule
        (``arrival_steps`` consecutive steps above ``arrival_threshold``) is applied here on its
        reported streak, so that the loop can drive on for the rest of the horizon."""
        if self.countdown is not None and self.countdown <= 0:
            return Command(0.0, 0.0), True, float("nan")
        step = self.nav.step(feature=feature, odometry=odometry, pixels=pixels)
        if self.countdown is None and step.arrived_streak >= self.arrival_steps:
            self.countdown = self.horizon
        if self.countdown is not None:
            if self.countdown <= 0:
                return Command(0.0, 0.0), True, step.arrival_prob
            self.countdown -= 1
        return step.command, False, step.arrival_prob


# ----------------------------------------------------------------------------- the oracle


def _arclength(route: np.ndarray) -> np.ndarray:
    return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(route, axis=0), axis=1))]


def _point_at(route: np.ndarray, s_V: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
    """Point at arc length ``s`` of the polyline and its unit right-hand normal."""
    s = float(np.clip(s, 0.0, s_V[-1]))
    k = int(np.clip(np.searchsorted(s_V, s, side="right") - 1, 0, len(route) - 2))
    seg = route[k + 1] - route[k]
    n = max(float(np.linalg.norm(seg)), 1e-9)
    t = seg / n
    return route[k] + t * (s - s_V[k]), np.array([t[1], -t[0]])


class OracleDriver:
    """Follows the planned route by pure pursuit at the walkers' speed, steps aside (within the
    sidewalk) or changes pace for pedestrians it would meet in the next seconds, and stops a little before the
    point abreast the goal, where the landmark is in view ahead. It reads the true map state:
    an upper bound on what the episodes allow, not a method."""

    LOOKAHEAD_M = 2.0

    def __init__(self, episode: Episode, sim: SimConfig, city):
        self.ep, self.sim, self.city = episode, sim, city
        self.s_V = _arclength(episode.route)
        self.max_offset = max(city.sidewalk / 2 - sim.body_radius_m - 0.15, 0.0)
        self.offset, self.speed, self._calls = 0.0, sim.step_length_m, 0

    def progress(self, xz: np.ndarray) -> float:
        """Arc length of the route point nearest ``xz``."""
        r = self.ep.route
        a, b = r[:-1], r[1:]
        ab = b - a
        t = np.clip(((xz - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-12), 0, 1)
        d = np.linalg.norm(a + t[:, None] * ab - xz, axis=1)
        k = int(np.argmin(d))
        return float(self.s_V[k] + t[k] * np.linalg.norm(ab[k]))

    def _choose_way(self, s: float, clock: float, v: float) -> tuple[float, float]:
        """(lateral offset, speed) of the next seconds with the most room from the pedestrians."""
        peds = self.city.pedestrians
        if len(peds.speed) == 0:
            return 0.0, v
        times = np.arange(0.0, 4.01, 0.25)
        future = peds.positions(clock + times)  # (T, Q, 2)
        best, best_key = (0.0, v), None
        for speed in (v, 0.5 * v, 1.2 * v):
            pts, normals = zip(*(_point_at(self.ep.route, self.s_V, s + speed * t) for t in times))
            offsets = np.linspace(-self.max_offset, self.max_offset, 9)
            cand = np.asarray(pts)[None] + offsets[:, None, None] * np.asarray(normals)[None]  # (O, T, 2)
            clearance = np.linalg.norm(future[None] - cand[:, :, None], axis=-1).min(axis=(1, 2))  # (O,)
            for o, room in zip(offsets, clearance):
                # Enough room (1 m): the nominal speed and the smallest change of offset win; else the most room.
                key = (0, speed != v, abs(o - self.offset)) if room >= 1.0 else (1, -room, 0.0)
                if best_key is None or key < best_key:
                    best, best_key = (float(o), float(speed)), key
        return best

    def act(self, xz: np.ndarray, psi: float, clock: float) -> tuple[Command, bool]:
        s = self.progress(xz)
        if s >= self.s_V[-1] - self.sim.oracle_stop_before_m:
            return Command(0.0, 0.0), True
        v = min(self.sim.step_length_m, self.sim.max_v)
        if self._calls % 3 == 0:  # re-plan the side step and pace about three times a second
            self.offset, self.speed = self._choose_way(s, clock, v)
        self._calls += 1
        v = self.speed
        p, n = _point_at(self.ep.route, self.s_V, s + self.LOOKAHEAD_M)
        target = p + self.offset * n - xz
        fwd = target[0] * np.sin(psi) + target[1] * np.cos(psi)
        right = target[0] * np.cos(psi) - target[1] * np.sin(psi)
        bearing = float(np.arctan2(right, fwd))
        dist = max(float(np.hypot(fwd, right)), 1e-6)
        w = -2.0 * v * np.sin(bearing) / dist  # pure pursuit curvature; right (bearing > 0) is w < 0
        w = float(np.clip(w, -2 * self.sim.max_w, 2 * self.sim.max_w))
        return Command(v if abs(bearing) < np.pi / 2 else 0.0, w), False


def render_pixels(city, xz: np.ndarray, psi: float, clock: float, size: int) -> np.ndarray:
    """The current frame's RGB pixels for film_image policies, drawn as the training frames of the
    benchmark are (``data.frames.SynthFrames``): smaller sizes drawn at SYNTH_DRAW_SIZE and area-averaged."""
    from urbannav_jax.data.frames import SYNTH_DRAW_SIZE

    if size >= SYNTH_DRAW_SIZE:
        return picture.draw_frame(city, xz, psi, clock, size=size)
    import cv2

    big = picture.draw_frame(city, xz, psi, clock, size=SYNTH_DRAW_SIZE)
    return cv2.resize(big, (size, size), interpolation=cv2.INTER_AREA)
