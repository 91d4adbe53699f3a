"""The UrbanNav policy (docs/REFERENCE.md, "Architecture") in Flax Linen: ``layers`` holds the
blocks, ``film_image`` the authors' image CNN, ``policy`` the model and its functional ``init`` /
``apply``, ``summary`` the parameter table."""

from urbannav_jax.models.policy import Outputs, UrbanNavPolicy, apply, count_params, forward, init, make_module

__all__ = ["Outputs", "UrbanNavPolicy", "apply", "count_params", "forward", "init", "make_module"]
