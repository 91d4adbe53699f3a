"""The old home of the baselines; they live in ``urbannav_jax.evaluation.baselines`` now."""

from urbannav_jax.evaluation.baselines import constant_velocity

__all__ = ["constant_velocity"]
