"""``python -m urbannav_jax.extract``: see the package docstring."""

from urbannav_jax.errors import run_command
from urbannav_jax.extract.cli import main

run_command(main)
