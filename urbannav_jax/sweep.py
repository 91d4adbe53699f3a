"""``python -m urbannav_jax.sweep``: the ``urbannav sweep`` command (urbannav_jax/training/sweep.py)."""

from urbannav_jax.errors import run_command
from urbannav_jax.training.sweep import main

if __name__ == "__main__":
    run_command(main)
