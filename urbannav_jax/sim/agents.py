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

import collections
import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from urbannav_jax.config import Config, SimConfig
from urbannav_jax.models import policy as policy_lib
from urbannav_jax.runtime import bundle
from urbannav_jax.runtime.bundle import PolicySpec, TensorSpec
from urbannav_jax.runtime.controller import Command
from urbannav_jax.runtime.navigator import Navigator, NavigatorConfig
from urbannav_jax.sim import world
from urbannav_jax.sim.episodes import Episode
from urbannav_jax.synth import picture

# RunPolicy's outputs beside the bundle's: every predicted path (B, K, P, 2) and its score (B, K)
MODES, MODE_PROBS = "modes", "mode_probs"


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
        wp, heading, prob, modes, mode_probs = self._fn(
            self.variables, inputs[bundle.OBS_FEATURES], inputs[bundle.TEXT_FEATURE], inputs[bundle.PAST_POSES], image)
        return {bundle.WAYPOINTS: np.asarray(wp), bundle.HEADINGS: np.asarray(heading),
                bundle.ARRIVAL_PROB: np.asarray(prob), MODES: np.asarray(modes), MODE_PROBS: np.asarray(mode_probs)}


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
        if out.modes is None:
            modes, mode_probs = out.waypoints[:, None], jnp.ones(out.waypoints.shape[:1] + (1,))
        else:
            modes, mode_probs = out.modes, jax.nn.softmax(out.mode_logits, axis=-1)
        return out.waypoints, heading, jax.nn.sigmoid(out.arrival_logit), modes, mode_probs

    return jax.jit(run)


class PathMemory:
    """The policy behind the bundle contract, following the best of its path scores filtered over
    the steps: each step's path k inherits the filtered score of the last step's path nearest to it
    (in the world frame, one step on), ``b_k = (1 - memory) p_k + memory b_last[nearest]``,
    renormalised. One score of a close call no longer decides the turn; a lasting preference does.
    ``pose`` (xz, psi) is the agent's, set before each call (the driver knows its odometry)."""

    def __init__(self, policy: RunPolicy, memory: float, metres_per_step: float):
        self.policy, self.memory, self.scale = policy, memory, metres_per_step
        self.spec = policy.spec
        self.pose: tuple[np.ndarray, float] | None = None
        self._paths: np.ndarray | None = None  # (K, P, 2) the last step's paths, world metres
        self._belief: np.ndarray | None = None  # (K,) their filtered scores

    def __call__(self, **inputs: np.ndarray) -> dict[str, np.ndarray]:
        out = self.policy(**inputs)
        modes, probs = out[MODES][0], out[MODE_PROBS][0].astype(np.float64)
        paths = world.from_relative(modes, *self.pose, self.scale)  # (K, P, 2) world metres
        if self._paths is None:
            belief = probs
        else:  # the agent has moved about one step along: compare path k with the last ones one step on
            gap = np.linalg.norm(paths[:, None, :-1] - self._paths[None, :, 1:], axis=-1).mean(-1)  # (K, K')
            belief = (1.0 - self.memory) * probs + self.memory * self._belief[gap.argmin(axis=1)]
        self._paths, self._belief = paths, belief / belief.sum()
        out[bundle.WAYPOINTS] = modes[int(self._belief.argmax())][None]
        return out


def navigator_config(sim: SimConfig, context: int) -> NavigatorConfig:
    return NavigatorConfig(waypoint_index=sim.waypoint_index, dt_s=1.0 / sim.obs_hz, max_v=sim.max_v,
                           max_w=sim.max_w, step_length_m=sim.step_length_m, context=context,
                           arrival_threshold=sim.arrival_threshold, arrival_steps=sim.arrival_steps,
                           poses="odometry")


def steps_after_arrival(pred: int, sim: SimConfig) -> int:
    """Steps driven on once the arrival rule fires: to the label's goal frame, pred + 1 frames after
    the first arrived one, which the rule confirms arrival_steps - 1 frames later."""
    return pred + 2 - sim.arrival_steps if sim.finish_horizon else 0


class PolicyDriver:
    """One method's driver for one episode: a fresh Navigator, the instruction's text feature."""

    plan: np.ndarray | None = None  # the path chosen at the last step ((P, 2) step units, egocentric)

    def __init__(self, policy: RunPolicy, sim: SimConfig, text_feature: np.ndarray, image_size: int | None,
                 drive_on: int | None = None):
        # The Navigator itself never stops (arrival_steps out of reach); act() applies its rule.
        cfg = dataclasses.replace(navigator_config(sim, policy.cfg.sampler.context), arrival_steps=1 << 30)
        # several paths and a memory over their scores: the Navigator follows the filtered choice
        self.memory = PathMemory(policy, sim.mode_memory, sim.step_length_m) \
            if sim.mode_memory > 0 and policy.cfg.model.waypoint_modes > 1 else None
        self.nav = Navigator(policy if self.memory is None else self.memory, cfg)
        self.arrival_steps = sim.arrival_steps
        # steps to drive once the rule fires: calibrated on the run's training walks (sim.arrival), or
        # the label's own count
        self.horizon = drive_on if drive_on is not None and sim.finish_horizon \
            else steps_after_arrival(policy.cfg.sampler.pred, sim)
        self.countdown: int | None = None  # steps left to drive once the rule has fired (None: not yet)
        self.text = text_feature
        self.nav.set_goal(text_feature)
        self.image_size = image_size
        # the features of the context the policy saw at the last step (recorded by urbannav dagger)
        self.context: collections.deque = collections.deque(maxlen=policy.cfg.sampler.context)

    def warm_up(self, features: list[np.ndarray], odometry: list, pixels: list) -> None:
        """Fill the Navigator's context with the walk that led to the start (as every training
        window has 8 walking frames), then start the arrival state over (``set_goal``)."""
        for f, o, p in zip(features, odometry, pixels):
            if self.memory is not None:
                self.memory.pose = world.from_pose2d(o)
            self.nav.step(feature=f, odometry=o, pixels=p)
            self.context.append(f)
        self.nav.set_goal(self.text)

    def act(self, feature: np.ndarray, odometry, pixels: np.ndarray | None):
        """(command, stopped, arrival probability) of one 1 Hz step. The Navigator's arrival rule
        (``arrival_steps`` consecutive steps above ``arrival_threshold``) is applied here on its
        reported streak, so that the loop can drive on for the rest of the horizon."""
        if self.countdown is not None and self.countdown <= 0:
            return Command(0.0, 0.0), True, float("nan")
        if self.memory is not None:
            self.memory.pose = world.from_pose2d(odometry)
        step = self.nav.step(feature=feature, odometry=odometry, pixels=pixels)
        self.context.append(feature)
        self.plan = step.waypoints
        if self.countdown is None and step.arrived_streak >= self.arrival_steps:
            self.countdown = self.horizon
        if self.countdown is not None:
            if self.countdown <= 0:
                return Command(0.0, 0.0), True, step.arrival_prob
            self.countdown -= 1
        return step.command, False, step.arrival_prob


# ----------------------------------------------------------------------------- the oracle


def arclength(route: np.ndarray) -> np.ndarray:
    return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(route, axis=0), axis=1))]


def points_at(route: np.ndarray, s_V: np.ndarray, s_K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, 2) points at arc lengths ``s_K`` of the polyline and their unit right-hand normals."""
    s_K = np.clip(s_K, 0.0, s_V[-1])
    k = np.clip(np.searchsorted(s_V, s_K, side="right") - 1, 0, len(route) - 2)
    seg = route[k + 1] - route[k]
    t = seg / np.maximum(np.linalg.norm(seg, axis=1, keepdims=True), 1e-9)
    return route[k] + t * (s_K - s_V[k])[:, None], np.stack([t[:, 1], -t[:, 0]], axis=1)


def project_onto(route: np.ndarray, s_V: np.ndarray, xz_K: np.ndarray, near_K: np.ndarray | None = None,
                 window: float = 6.0) -> np.ndarray:
    """(K,) arc length of the route point nearest each of ``xz_K``. With ``near_K`` (the arc
    lengths a moment ago) only segments within ``window`` metres of it count, so a route that comes
    back close to itself (a corner, a crossing) cannot make the progress jump."""
    a, b = route[:-1], route[1:]
    ab = b - a
    rel = xz_K[:, None] - a[None]  # (K, S, 2)
    t = np.clip((rel * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0, 1)  # (K, S)
    d = np.linalg.norm(a + t[..., None] * ab - xz_K[:, None], axis=-1)
    s_KS = s_V[:-1] + t * np.linalg.norm(ab, axis=1)
    if near_K is not None:
        d = np.where(np.abs(s_KS - near_K[:, None]) <= window, d, np.inf)
    k = np.argmin(d, axis=1)
    return s_KS[np.arange(len(xz_K)), k]


class OracleDriver:
    """Follows the planned route by pure pursuit at the walkers' speed and stops a little before
    the point abreast the goal, where the landmark is in view ahead. A few times a second it picks
    a lateral offset (within the sidewalk) and a pace, among waiting, slowing, walking and hurrying,
    by simulating its own controller over the next seconds against the pedestrians' known paths.
    It reads the true map state: an upper bound on what the episodes allow, not a method."""

    LOOKAHEAD_M = 2.0
    PLAN_S = 3.0  # seconds simulated ahead for each candidate
    ROOM_M = 1.0  # a candidate that keeps this far from every pedestrian is safe
    OFFSETS = 9
    PACES = (1.0, 0.5, 1.25, 0.0)  # times the walkers' speed; the first is the nominal pace

    def __init__(self, episode: Episode, sim: SimConfig, city):
        self.ep, self.sim, self.city = episode, sim, city
        self.s_V = arclength(episode.route)
        self.max_offset = max(city.sidewalk / 2 - sim.body_radius_m - 0.15, 0.0)
        self.offset, self.speed, self._calls = 0.0, sim.step_length_m, 0
        self.s = 0.0

    def progress(self, xz: np.ndarray) -> float:
        """Arc length of the route point nearest ``xz`` (globally: for scoring and diagnostics)."""
        return float(project_onto(self.ep.route, self.s_V, np.asarray(xz, dtype=np.float64)[None])[0])

    def _command(self, xz, psi, s, offset, v):
        """Pure pursuit towards the route point LOOKAHEAD_M ahead, shifted by ``offset`` to the
        right; all arrays over K candidates. (linear, angular) speeds."""
        p, n = points_at(self.ep.route, self.s_V, s + self.LOOKAHEAD_M)
        right, fwd = world.relative_to(p + offset[:, None] * n, xz, psi, 1.0).T  # metres
        bearing = np.arctan2(right, fwd)
        dist = np.maximum(np.hypot(fwd, right), 1e-6)
        w = np.clip(-2.0 * v * np.sin(bearing) / dist, -2 * self.sim.max_w, 2 * self.sim.max_w)
        # Turn on the spot towards a target behind; a pace of 0 still turns (waiting, facing the way).
        return np.where(np.abs(bearing) < np.pi / 2, v, 0.0), np.where(v > 0, w, 0.0)

    def _choose_way(self, xz: np.ndarray, psi: float, clock: float, v: float) -> tuple[float, float]:
        """(lateral offset, speed) whose simulated next PLAN_S seconds keep the most room from the
        pedestrians: enough room (ROOM_M) at the nominal pace and the smallest change of offset wins."""
        peds = self.city.pedestrians
        if len(peds.speed) == 0:
            return 0.0, v
        # Only pedestrians that can come within ROOM_M of a candidate in PLAN_S count; with none,
        # every candidate is safe and the current offset at the nominal pace wins.
        reach = self.PLAN_S * (max(self.PACES) * v + float(np.abs(peds.speed).max())) + self.ROOM_M
        now = peds.positions(np.array([clock]))[0]
        near = np.linalg.norm(now - np.asarray(xz)[None], axis=1) <= reach
        if not near.any():
            return self.offset, v
        offsets = np.linspace(-self.max_offset, self.max_offset, self.OFFSETS)
        o_K = np.tile(offsets, len(self.PACES))
        v_K = np.repeat(np.asarray(self.PACES) * v, len(offsets))
        dt = 1.0 / (self.sim.obs_hz * self.sim.substeps)
        steps = int(round(self.PLAN_S / dt))
        future = peds.positions(clock + dt * np.arange(1, steps + 1))[:, near]  # (T, Q, 2)
        x_K = np.repeat(np.asarray(xz, dtype=np.float64)[None], len(o_K), axis=0)
        p_K = np.full(len(o_K), float(psi))
        s_K = np.full(len(o_K), self.s)
        room = np.full(len(o_K), np.inf)
        for k in range(steps):
            lin, ang = self._command(x_K, p_K, s_K, o_K, v_K)
            x_K, p_K = world.unicycle_many(x_K, p_K, lin, ang, dt)
            s_K = project_onto(self.ep.route, self.s_V, x_K, s_K)
            room = np.minimum(room, np.linalg.norm(future[k][None] - x_K[:, None], axis=-1).min(axis=1))
        safe = room >= self.ROOM_M
        key = np.where(safe, 0.0, 1.0) * 1e6 \
            + np.where(safe, (v_K != v) * 1e3 + np.abs(o_K - self.offset), -room)
        j = int(np.argmin(key))
        return float(o_K[j]), float(v_K[j])

    def act(self, xz: np.ndarray, psi: float, clock: float) -> tuple[Command, bool]:
        xz = np.asarray(xz, dtype=np.float64)
        self.s = float(project_onto(self.ep.route, self.s_V, xz[None], np.array([self.s]))[0])
        if self.s >= self.s_V[-1] - self.sim.oracle_stop_before_m:
            return Command(0.0, 0.0), True
        v = min(self.sim.step_length_m, self.sim.max_v)
        if self._calls % 3 == 0:  # re-plan the side step and pace about three times a second
            self.offset, self.speed = self._choose_way(xz, psi, clock, v)
        self._calls += 1
        lin, ang = self._command(xz[None], np.array([psi]), np.array([self.s]), np.array([self.offset]),
                                 np.array([self.speed]))
        return Command(float(lin[0]), float(ang[0])), False


def render_pixels(city, xz: np.ndarray, psi: float, clock: float, size: int) -> np.ndarray:
    """The current frame's RGB pixels for film_image policies, drawn as the training frames of the
    benchmark are (``synth.frames.SynthFrames``): smaller sizes drawn at SYNTH_DRAW_SIZE and area-averaged."""
    from urbannav_jax.synth.frames import SYNTH_DRAW_SIZE

    if size >= SYNTH_DRAW_SIZE:
        return picture.draw_frame(city, xz, psi, clock, size=size)
    import cv2

    big = picture.draw_frame(city, xz, psi, clock, size=SYNTH_DRAW_SIZE)
    return cv2.resize(big, (size, size), interpolation=cv2.INTER_AREA)
