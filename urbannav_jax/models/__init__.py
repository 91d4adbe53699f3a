"""The UrbanNav policy (docs/REFERENCE.md, "Architecture") in Flax Linen: ``layers`` holds the
blocks, ``film_image`` the authors' image CNN, ``policy`` the model and its functional ``init`` /
``apply``, ``summary`` the parameter table; the paper's baselines register their families with
``registry`` on import."""

from urbannav_jax.models import baselines as _baselines  # noqa: F401 - registers vint_clip, nomad_clip, lelan
from urbannav_jax.models.outputs import Outputs
from urbannav_jax.models.policy import UrbanNavPolicy, apply, count_params, forward, init, make_module

__all__ = ["Outputs", "UrbanNavPolicy", "apply", "count_params", "forward", "init", "make_module"]
