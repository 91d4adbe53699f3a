import sys

from urbannav_jax.sim import main

sys.exit(main())
