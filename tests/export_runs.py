"""Tiny finished run directories (config.yaml + params.safetensors + results.json) for export tests.

No training: random init params written the way a finished run writes them, so a bundle test
costs the export alone. ``data.root`` points at ``<run>_data`` unless a store root is given.
"""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path

import jax
import numpy as np
import pytest

from urbannav_jax import config as config_lib
from urbannav_jax.data.batch import Batch
from urbannav_jax.models import policy
from urbannav_jax.run_files import RunDir

# ONNX export needs jax2onnx (the export extra, in dev): without it the ONNX cases skip and the JAX
# cases still run.
HAVE_JAX2ONNX = importlib.util.find_spec("jax2onnx") is not None
needs_jax2onnx = pytest.mark.skipif(not HAVE_JAX2ONNX, reason="jax2onnx is not installed "
                                    "(pip install -e '.[export]' runs the ONNX export tests)")
BACKENDS = ["jax", pytest.param("onnx", marks=needs_jax2onnx)]

TINY_MODEL = dict(attn_dim=32, num_layers=1, num_heads=2, ff_factor=2, decoder_dims=(32, 16))
TINY_IMAGE = dict(image_size=16, image_channels=16, image_blocks=1, image_widths=(16,))


def random_variables(cfg: config_lib.Config, batch: Batch, seed: int) -> dict:
    """Variables of the init's structure filled from NumPy: tracing the init (eval_shape) is
    fast where running it eagerly takes a minute on a loaded 2-core machine."""
    shapes = jax.eval_shape(lambda k: policy.init(k, batch, cfg.model), jax.random.key(seed))
    rng = np.random.default_rng(seed)

    def fill(path, s):
        name = str(path[-1])
        if "var" in name:  # BatchNorm variance: positive
            return rng.uniform(0.5, 1.5, s.shape).astype(s.dtype)
        scale = 1.0 / np.sqrt(s.shape[0]) if len(s.shape) >= 2 else 0.1
        return (scale * rng.standard_normal(s.shape)).astype(s.dtype)

    return jax.tree_util.tree_map_with_path(fill, shapes)


def make_run_dir(path: str | Path, *, fusion: str = "film", d_v: int = 24, d_t: int = 16, seed: int = 0,
                 data_root: str | Path | None = None, dataset: str = "store", frame_size: int = 16,
                 text_blind: bool = False, **model) -> RunDir:
    path = Path(path)
    m = {**TINY_MODEL, **(TINY_IMAGE if fusion == "film_image" else {}), "fusion": fusion, **model}
    base = config_lib.Config()
    cfg = dataclasses.replace(
        base, model=dataclasses.replace(base.model, **m),
        data=dataclasses.replace(base.data, root=str(data_root or f"{path}_data"), dataset=dataset,
                                 frame_size=frame_size),
        train=dataclasses.replace(base.train, text_blind=text_blind))
    image = np.zeros((2, frame_size, frame_size, 3), np.uint8) if fusion == "film_image" else None
    batch = Batch(obs=np.zeros((2, 8, d_v)), future=None, text=np.zeros((2, d_t)), past=np.zeros((2, 8, 2)),
                  waypoints=np.zeros((2, 8, 2)), arrived=None, goal=None, step_scale=None, weight=None,
                  index=None, image=image)
    variables = random_variables(cfg, batch, seed)
    run = RunDir(path)
    run.write_config(cfg)
    run.save_params(variables)
    run.write_results({})
    return run
