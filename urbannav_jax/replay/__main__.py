"""``python -m urbannav_jax.replay``: the replay command, its input errors as one line."""

from urbannav_jax.errors import run_command
from urbannav_jax.replay import main

if __name__ == "__main__":
    run_command(main)
