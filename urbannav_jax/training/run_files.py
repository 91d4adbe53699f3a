"""The old path of ``urbannav_jax.run_files``, kept as an alias for one release: importing it gives
that very module (so monkeypatching either patches both)."""

import sys

from urbannav_jax import run_files

sys.modules[__name__] = run_files
