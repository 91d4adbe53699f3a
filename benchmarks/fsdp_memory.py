"""Per-device memory of the compiled train step at official dims, for train.fsdp = 1, 2, 4, 8.

    XLA_FLAGS=--xla_force_host_platform_device_count=8 python benchmarks/fsdp_memory.py \
        [--fsdp 1,2,4,8] [--fusions mlp,film] [--batch-size 16] [key=value ...]

Lowers and compiles ``loop.compile_train_step`` for configs/official.yaml on a data x fsdp mesh
of every (fake) device and prints ``compiled.memory_analysis()``: argument (state + batch),
output (new state + metrics), temp and generated-code sizes, in MiB per device. Nothing is
initialized or run: the state is ``loop.abstract_train_state`` (shapes and shardings only).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import numpy as np

from urbannav_jax import config as config_lib
from urbannav_jax import distributed
from urbannav_jax.data.batch import Batch
from urbannav_jax.training import loop, optim

ROOT = Path(__file__).resolve().parent.parent
D_V, D_T = 1024, 512  # DINOv2-L/14 and CLIP ViT-B/32 features (configs/official.yaml)
MIB = 2**20


def example(batch_size: int, cfg: config_lib.Config) -> Batch:
    """A batch of the training shapes (values do not matter: nothing runs)."""
    b, t, h = batch_size, cfg.sampler.context, cfg.sampler.pred
    f16, f32 = np.float16, np.float32
    return Batch(obs=np.zeros((b, t, D_V), f16), future=np.zeros((b, h, D_V), f16), text=np.zeros((b, D_T), f16),
                 past=np.zeros((b, t, 2), f32), waypoints=np.zeros((b, h, 2), f32), arrived=np.zeros(b, f32),
                 goal=np.zeros((b, 2), f32), step_scale=np.ones(b, f32), weight=np.ones(b, f32),
                 index=np.arange(b))


def measure(cfg: config_lib.Config, fsdp: int, batch_size: int) -> dict[str, float]:
    mesh = distributed.make_mesh(fsdp=fsdp)
    tx = optim.make_optimizer(cfg.optim, 100_000)
    batch = example(batch_size, cfg)
    state = loop.abstract_train_state(batch, cfg.model, tx, mesh)
    with loop.one_off_setup():
        compiled = loop.compile_train_step(cfg, tx, mesh, state, batch, jax.random.key(0))
    m = compiled.memory_analysis()
    params = sum(int(np.prod(a.shape)) for a in jax.tree.leaves(state.params))
    return {"params": params, "argument": m.argument_size_in_bytes / MIB, "output": m.output_size_in_bytes / MIB,
            "temp": m.temp_size_in_bytes / MIB, "code": m.generated_code_size_in_bytes / MIB}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--fsdp", default="1,2,4,8")
    p.add_argument("--fusions", default="mlp,film")
    p.add_argument("--batch-size", type=int, default=16, help="global batch (configs/official.yaml: 16)")
    p.add_argument("overrides", nargs="*")
    args = p.parse_args()
    print(f"{jax.device_count()} {jax.devices()[0].platform} devices, global batch {args.batch_size}; MiB per device")
    print("| fusion | params | fsdp | argument | output | temp | generated code |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for fusion in args.fusions.split(","):
        cfg = config_lib.load_config(ROOT / "configs" / "official.yaml", [f"model.fusion={fusion}", *args.overrides])
        for fsdp in (int(f) for f in args.fsdp.split(",")):
            r = measure(cfg, fsdp, args.batch_size)
            print(f"| {fusion} | {r['params']:,} | {fsdp} | {r['argument']:.1f} | {r['output']:.1f} | "
                  f"{r['temp']:.1f} | {r['code']:.2f} |", flush=True)


if __name__ == "__main__":
    main()
