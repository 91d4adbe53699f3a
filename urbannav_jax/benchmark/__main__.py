from urbannav_jax.benchmark import main
from urbannav_jax.errors import run_command

run_command(main)
