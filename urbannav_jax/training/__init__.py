"""Training: losses, optimiser, train state, the loop. Import the submodule you need
(``urbannav_jax.training.losses``, ``...loop``); importing the package loads nothing."""
