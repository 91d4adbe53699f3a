"""urbannav-jax: UrbanNav (AAAI 2026) in JAX/Flax.

Importing the package is cheap on purpose: the metrics and the robot runtime are used
in processes that must not pay for (or even have) Flax, Optax, Orbax or Grain. Import the
subpackages you need: ``urbannav_jax.metrics``, ``urbannav_jax.data``, ``urbannav_jax.models``,
``urbannav_jax.training``, ``urbannav_jax.encoders``.
"""

__version__ = "0.1.0"
