"""The UrbanNav policy (SPEC 4) in Flax Linen: ``layers`` holds the blocks, ``policy`` the model
and its functional ``init`` / ``apply``."""

from urbannav_jax.models.policy import Outputs, UrbanNavPolicy, apply, count_params, forward, init, make_module

__all__ = ["Outputs", "UrbanNavPolicy", "apply", "count_params", "forward", "init", "make_module"]
