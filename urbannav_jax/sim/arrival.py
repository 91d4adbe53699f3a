"""How far past the arrival rule's firing a run's policy should drive before it stops, measured on
its own training walks.

The arrival label says "the goal frame is pred + 1 frames ahead" at exactly one offset, and the
negatives start 11 or more frames before a goal, so a trained head's probability rises a few
frames early: driving pred + 1 frames past the first arrived one stops short. Here the rule
(``arrival_steps`` consecutive frames above ``arrival_threshold``) is run open loop on the
training walks' approaches to each goal it could label arrived (within ``sampler.arrived_threshold``
metres at the goal frame), and the steps to drive on are the median number of frames from its
firing to the goal frame (the label's count when it fires too rarely for a median). Only
training walks are read: the closed loop's cities and episodes play no part.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from urbannav_jax.config import SimConfig
from urbannav_jax.runtime import bundle
from urbannav_jax.sim.agents import steps_after_arrival
from urbannav_jax.sim.world import relative_to
from urbannav_jax.synth.build import Encoders, split_trajectory

LOOK_BACK = 30  # frames before each goal frame where the rule may fire
MIN_FIRINGS = 20  # fewer firings than this: their median is noise, the label's count is kept


@dataclass(frozen=True)
class Calibration:
    drive_on: int  # steps to drive once the rule fires
    approaches: int  # goal approaches read
    fired: int  # approaches on which the rule fired before the goal frame
    offsets: tuple[int, ...]  # frames from the firing to the goal frame, one per firing

    def to_json(self) -> dict:
        counts = np.bincount(np.asarray(self.offsets, dtype=np.int64)) if self.offsets else np.zeros(0)
        return {"drive_on": self.drive_on, "approaches": self.approaches, "fired": self.fired,
                "offset_counts": {int(k): int(v) for k, v in enumerate(counts) if v}}


def _approaches(tr, context: int, radius: float, look_back: int):
    """(goal frame, instruction) of each goal the walk reaches within ``radius`` metres, the first
    instruction of each, with ``look_back`` frames of walk before it."""
    seen = set()
    for t in tr.targets:
        if t.t_g in seen or t.distance >= radius or t.t_g - look_back < context - 1:
            continue
        seen.add(t.t_g)
        yield t.t_g, t.instruction


def calibrate(policy, enc: Encoders, sim: SimConfig, walks_per_city: int = 4,
              look_back: int = LOOK_BACK, min_firings: int = MIN_FIRINGS) -> Calibration:
    """The drive-on steps of ``policy`` (a ``RunPolicy``) from the first ``walks_per_city`` training
    walks of each training city; the label's own count when the rule fires there fewer than
    MIN_FIRINGS times (a text-blind policy cannot tell which landmark is meant, and rarely does),
    and for a policy that reads pixels (``fusion=film_image``)."""
    cfg = policy.cfg
    c, pred = cfg.sampler.context, cfg.sampler.pred
    if getattr(policy, "reads_pixels", False):
        # drawing every look-back frame's pixels would cost minutes: such a policy keeps the label's count
        return Calibration(steps_after_arrival(pred, sim), 0, 0, ())
    offsets, approaches = [], 0
    for city in range(cfg.synth.train_cities):
        for w in range(min(walks_per_city, cfg.synth.walks_per_city)):
            tr = split_trajectory("train", cfg.synth, city, w, enc)
            xz, yaw = tr.walk.frames()
            scale = float(np.linalg.norm(np.diff(xz, axis=0), axis=1).mean())
            for t_g, text in _approaches(tr, c, cfg.sampler.arrived_threshold, look_back):
                approaches += 1
                frames = np.arange(t_g - look_back, t_g)
                obs = np.stack([tr.visual[i - c + 1: i + 1] for i in frames]).astype(np.float32)
                past = np.stack([relative_to(xz[i - c + 1: i + 1], xz[i], yaw[i], scale) for i in frames])
                feat = np.repeat(enc.text([text]), len(frames), axis=0).astype(np.float32)
                out = policy(**{bundle.OBS_FEATURES: obs, bundle.TEXT_FEATURE: feat,
                                bundle.PAST_POSES: past.astype(np.float32)})
                above = out[bundle.ARRIVAL_PROB] > sim.arrival_threshold
                streak = np.convolve(above.astype(int), np.ones(sim.arrival_steps, int), "full")[: len(above)]
                hits = np.flatnonzero(streak >= sim.arrival_steps)
                if len(hits):
                    offsets.append(int(t_g - frames[hits[0]]))
    drive_on = int(round(float(np.median(offsets)))) if len(offsets) >= min_firings \
        else steps_after_arrival(pred, sim)
    return Calibration(drive_on, approaches, len(offsets), tuple(offsets))
