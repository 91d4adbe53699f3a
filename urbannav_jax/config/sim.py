"""The closed loop's constants (``sim``): the simulated city's observation rate, the agent's
controller and body, the episode's limits and how collisions count. Every key is resumable: the
closed loop reads a finished run, it never changes what a run trains. ``urbannav closed-loop``
sets some of them from its flags; the module docstrings of ``sim/`` say why these values."""

from __future__ import annotations

import typing
from dataclasses import dataclass
from typing import Literal

from urbannav_jax.config.fields import NON_NEGATIVE, POSITIVE, UNIT_OPEN, ConfigError, Rule, knob

PedestrianRule = Literal["at_fault", "any", "none"]
PEDESTRIAN_RULES: tuple[str, ...] = typing.get_args(PedestrianRule)
_ANGLE = Rule(lambda v: 0 < v <= 180, "in (0, 180] degrees")


@dataclass(frozen=True)
class SimConfig:
    """Every constant of the closed loop; constructed directly (the closed loop's flags), it checks
    its own ranges, with the same one-line errors as a loaded config."""

    obs_hz: float = knob(1.0, POSITIVE, resumable=True)  # the benchmark's frame rate: one policy call a second
    substeps: int = knob(10, POSITIVE, resumable=True)  # unicycle integration / collision checks per period
    step_length_m: float = knob(1.3, POSITIVE, resumable=True)  # metres per waypoint step (the walkers' 1 Hz step)
    max_v: float = knob(1.4, POSITIVE, resumable=True)  # m/s, about the walkers' mean speed (1.2-1.5 m/s)
    max_w: float = knob(0.8, POSITIVE, resumable=True)  # rad/s
    waypoint_index: int = knob(1, NON_NEGATIVE, resumable=True)
    arrival_threshold: float = knob(0.5, UNIT_OPEN, resumable=True)  # of the arrival probability
    arrival_steps: int = knob(2, POSITIVE, resumable=True)  # consecutive 1 Hz steps above the threshold
    success_radius_m: float = knob(6.0, POSITIVE, resumable=True)  # the benchmark's goal radius
    facing_deg: float = knob(60.0, _ANGLE, resumable=True)  # the landmark within this bearing (half the FoV)
    body_radius_m: float = knob(0.25, NON_NEGATIVE, resumable=True)  # the agent's and every pedestrian's
    # time limit = time_factor * shortest / step_length + time_slack_s
    time_factor: float = knob(2.0, POSITIVE, resumable=True)
    time_slack_s: float = knob(15.0, NON_NEGATIVE, resumable=True)
    night_feature_noise: float = knob(0.5, NON_NEGATIVE, resumable=True)  # at night (the benchmark's is 0.1)
    oracle_stop_before_m: float = knob(3.0, NON_NEGATIVE, resumable=True)  # short of the point abreast the goal
    # After the Navigator's arrival rule fires, drive on to the label's goal frame before stopping:
    # an "arrived" training sample's current frame is pred + 1 frames before its goal frame, and the
    # rule fires arrival_steps - 1 frames after the first arrived one (``PolicyDriver.horizon``).
    finish_horizon: bool = knob(True, resumable=True)
    # Which pedestrian contacts end an episode. The city's pedestrians replay fixed paths and never
    # make way, as real ones do for a robot, so by default only contacts the agent is at fault for
    # count (it is moving and the pedestrian is in front of it, as "at-fault" collisions are scored
    # against non-reactive agents in driving benchmarks): "at_fault", "any" or "none" (drawn and
    # seen, never a collision).
    pedestrian_collisions: PedestrianRule = knob("at_fault", resumable=True)
    at_fault_speed: float = knob(0.1, NON_NEGATIVE, resumable=True)  # m/s: below it the agent stands
    # A policy with several predicted paths (model.waypoint_modes > 1) follows the best-scored one of
    # each step (0, as it was trained and as the bundle exports it), or the best of its path scores
    # filtered over the steps with this much memory (``PathMemory``): at a corner the scores of the
    # turning and the straight path are close, and the per-step choice flips between them.
    mode_memory: float = knob(0.0, UNIT_OPEN, resumable=True)

    def __post_init__(self):
        if self.pedestrian_collisions not in PEDESTRIAN_RULES:  # a loaded config's Literal is checked on load
            raise ConfigError(f"sim.pedestrian_collisions={self.pedestrian_collisions!r}: expected one of "
                              f"{', '.join(PEDESTRIAN_RULES)}")
        for name, f in self.__dataclass_fields__.items():
            rule, value = f.metadata.get("rule"), getattr(self, name)
            if rule is not None and not rule.check(value):
                raise ConfigError(f"sim.{name}={value!r}: expected {rule.expected}")
