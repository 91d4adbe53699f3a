"""The old path of ``urbannav_jax.distributed``, kept as an alias for one release: importing it gives
that very module (so monkeypatching either patches both)."""

import sys

from urbannav_jax import distributed

sys.modules[__name__] = distributed
