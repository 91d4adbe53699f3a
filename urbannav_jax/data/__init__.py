"""Data: the feature store, pose geometry, the authors' sampler, the Batch type, Grain pipelines.

Kept light: importing ``urbannav_jax.data`` loads NumPy only; Grain is imported by
``urbannav_jax.data.pipeline`` alone. No flax/optax here.
"""

from urbannav_jax.data.batch import Batch
from urbannav_jax.data.store import FeatureStore, StoreError, Target, open_splits
from urbannav_jax.data.store_writer import StoreWriter

__all__ = ["Batch", "FeatureStore", "StoreError", "StoreWriter", "Target", "open_splits"]
