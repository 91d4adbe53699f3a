"""The frozen encoders of an extraction run: DINOv2 data parallel over the devices, CLIP text.

The vision encoder is the package's DINOv2 with its weights replicated over the training mesh
(``urbannav_jax.distributed``) and each batch split along its rows, jitted once through
``encoders.frozen.FrozenParams``; the caller overlaps host and device work with
``encoders.frozen.dispatch_ahead``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from urbannav_jax.extract.options import ExtractError, ExtractOptions

if TYPE_CHECKING:
    import jax

    from urbannav_jax.encoders import ImagePreprocess, TextEncoder

_HASH_CHUNK = 1 << 24


def directory_sha256(directory: Path) -> str:
    """Content hash of a checkpoint directory's files (weights, config, tokenizer)."""
    sha = hashlib.sha256()
    for f in sorted(p for p in directory.iterdir() if p.is_file() and not p.name.startswith(".")):
        sha.update(f"{f.name}\0{f.stat().st_size}\0".encode())
        with open(f, "rb") as fh:
            while chunk := fh.read(_HASH_CHUNK):
                sha.update(chunk)
    return sha.hexdigest()


class ShardedVision:
    """DINOv2 features of uint8 frame batches, data parallel over every device.

    ``__call__(frames (B, h, w, 3) uint8) -> (B, dim) float16`` device array, dispatched
    asynchronously; B is always ``batch_size`` (the caller pads), so it compiles once. Rows are
    ``[CLS, pooled grid row-major]`` exactly as ``VisionEncoder.encode`` lays them out.
    """

    def __init__(self, path: Path, *, preprocess: ImagePreprocess, dtype: str, pool_grid: tuple[int, int] | None,
                 batch_size: int, num_devices: int | None = None):
        import jax
        import jax.numpy as jnp

        from urbannav_jax.distributed import batch_sharded, make_mesh, replicated
        from urbannav_jax.encoders import dinov2
        from urbannav_jax.encoders.frozen import FrozenParams, parse_dtype
        from urbannav_jax.encoders.hf_checkpoint import SafetensorsWeights, checkpoint_dir, read_config

        directory = checkpoint_dir(path)
        compute = parse_dtype(dtype)
        spec = dinov2.DinoV2Spec.from_config(read_config(directory), directory)
        params = dinov2.load_params(SafetensorsWeights(directory), spec)
        # The package's encoder object checks the mapped tree against the module and names the
        # features as `load_vision_encoder` does; it never puts its own copy on a device.
        named = dinov2.VisionEncoder(directory, spec, params, dtype, pool_grid, preprocess, batch_size)
        self.name, self.dim, self.preprocess = named.name, named.dim, preprocess
        self.dtype, self.pool_grid = dtype, None if pool_grid is None else tuple(pool_grid)
        del named

        self.mesh = make_mesh(num_devices) if jax.process_count() == 1 else _local_mesh(num_devices)
        self.devices = list(self.mesh.devices.flat)
        n = len(self.devices)
        self.batch_size = -(-batch_size // n) * n
        self._rows = batch_sharded(self.mesh)
        module = dinov2.DinoV2(spec, compute, self.pool_grid)

        def forward(params, frames_BxHxWx3):
            cls_BxD, grid = module.apply({"params": params}, preprocess.normalize(frames_BxHxWx3))
            if grid is not None:
                cls_BxD = jnp.concatenate([cls_BxD, grid.reshape(grid.shape[0], -1)], axis=1)
            return cls_BxD.astype(jnp.float16)  # the store's dtype; halves the copy to the host

        self._forward = FrozenParams(params, compute, sharding=replicated(self.mesh)).jit(forward)

    def __call__(self, frames_BxHxWx3: np.ndarray) -> jax.Array:
        import jax

        if frames_BxHxWx3.shape[0] != self.batch_size:
            raise ValueError(f"ShardedVision: expected a batch of {self.batch_size} frames, got {frames_BxHxWx3.shape}")
        return self._forward(jax.device_put(frames_BxHxWx3, self._rows))


def _local_mesh(num_devices: int | None) -> jax.sharding.Mesh:
    """This process's own devices: with several JAX processes each one extracts its own shard
    (shards.py), so its batches never cross to another process's devices."""
    import jax

    devices = jax.local_devices()
    return jax.sharding.Mesh(np.asarray(devices[: num_devices or len(devices)]), ("data",))


@dataclass
class Encoders:
    """The two frozen encoders of a run and their identities (for resuming and the manifest)."""

    vision: ShardedVision
    text: TextEncoder
    identity: dict[str, dict[str, str]]  # {"vision_encoder": {path, name, sha256}, "text_encoder": ...}

    @classmethod
    def load(cls, vision_path: Path, text_path: Path, *, preprocess: ImagePreprocess, dtype: str = "float32",
             pool_grid: tuple[int, int] | None = None, batch_size: int = 64, text_batch_size: int = 256,
             num_devices: int | None = None) -> Encoders:
        from urbannav_jax.encoders import load_text_encoder

        vision = ShardedVision(Path(vision_path), preprocess=preprocess, dtype=dtype, pool_grid=pool_grid,
                               batch_size=batch_size, num_devices=num_devices)
        text = load_text_encoder(text_path, dtype, batch_size=text_batch_size)
        identity = {
            key: {"path": str(Path(p).resolve()), "name": name, "sha256": directory_sha256(Path(p))}
            for key, p, name in (("vision_encoder", vision_path, vision.name), ("text_encoder", text_path, text.name))
        }
        return cls(vision, text, identity)


def load_encoders(options: ExtractOptions, num_devices: int | None = None) -> Encoders:
    from urbannav_jax.encoders import ImagePreprocess

    preprocess = ImagePreprocess(resize=options.resize, crop=options.crop)
    return Encoders.load(options.vision_encoder, options.text_encoder, preprocess=preprocess, dtype=options.dtype,
                         pool_grid=options.pool_grid, batch_size=options.batch_size,
                         text_batch_size=options.text_batch_size, num_devices=num_devices)


def check_encoders_match(options: ExtractOptions, encoders: Encoders) -> None:
    v = encoders.vision
    loaded = (v.preprocess.crop, v.preprocess.resize, v.dtype, v.pool_grid)
    size = lambda x: None if x is None else tuple(x)
    asked = (size(options.crop), size(options.resize), options.dtype, size(options.pool_grid))
    if loaded != asked:
        raise ExtractError(f"extract(): encoders loaded with crop, resize, dtype, pool_grid = {loaded}, "
                           f"the options say {asked}")
