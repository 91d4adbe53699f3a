"""The embedded procedural benchmark: seeded cities, walks routed to named landmarks, fixed
feature projections for both modalities, written as feature stores (train, test_seen,
test_unseen) so that ``python train.py`` needs no download.

    from urbannav_jax.synth import ensure_benchmark
    ensure_benchmark("data/urbannav_synth", SynthConfig())   # builds on first use, ~tens of s

Modules: ``city`` (street grid, sidewalks, landmark taxonomy, pedestrians), ``walks`` (routing
and human-like kinematics, DPVO-style poses), ``render`` (visibility, pinhole boxes, goal events,
visual features), ``picture`` (the camera's drawn RGB frames, for the pixel policy), ``language``
(instructions, text encoder), ``build`` (splits and stores), ``frames`` (the stores' frame source,
registered with ``data.frames`` on import).
"""

from urbannav_jax.synth.build import (
    ENCODERS,
    SPLITS,
    Encoders,
    SynthTrajectory,
    build_benchmark,
    describe_split,
    ensure_benchmark,
    generate_split,
    parse_traj_id,
    split_city,
    split_trajectory,
    split_walk,
)
from urbannav_jax.synth.frames import SynthFrames

__all__ = ["ENCODERS", "SPLITS", "Encoders", "SynthFrames", "SynthTrajectory", "build_benchmark", "describe_split",
           "ensure_benchmark", "generate_split", "parse_traj_id", "split_city", "split_trajectory", "split_walk"]
