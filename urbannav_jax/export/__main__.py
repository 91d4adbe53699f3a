from urbannav_jax.errors import run_command
from urbannav_jax.export import main

run_command(main)
