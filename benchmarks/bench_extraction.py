"""Feature-extraction throughput: the Flax DINOv2 encoder vs transformers' PyTorch model, and the
whole ``urbannav_jax.extract`` pipeline.

    python -m benchmarks.bench_extraction                       # from the repo root; DINOv2-S/14, 224 px, batch 32
    python -m benchmarks.bench_extraction --batch-size 64 --runs 7
    python -m benchmarks.bench_extraction --pipeline            # JPEGs -> store, frames/s of extract()
    python -m benchmarks.bench_extraction --pipeline --frames 224 --trajectories 6 --frames-per-trajectory 40

``--pipeline``: an official-layout dataset of 360x640 JPEG frames (tests/official_fixtures.py)
and a small random DINOv2 (``--hidden``, ``--layers``, ``--heads``; tests/tiny_checkpoints.py)
go through ``extract()`` with the default 350x630 crop: validation, Grain decoding, the sharded
encoder, the work directory and the store. The first extraction compiles and is not timed; each
figure is one later extraction (``--restart``) of the whole split, its encoding phase timed as
``SplitResult.frames_per_s`` reports it (the best and median of ``--runs``).

Random weights in a DINOv2-S/14 sized model (hidden 384, 12 layers, 6 heads, patch 14,
position embeddings for 518 px as the released checkpoints, so both sides resample them), saved
with ``save_pretrained`` and loaded by ``load_vision_encoder``. Each side takes uint8 frames and
returns float32 CLS features on the host: normalisation, forward and the copy back are timed.
JAX runs jitted in float32 and bfloat16; PyTorch in float32 under ``torch.inference_mode``.
Compilation and one warmup pass are excluded; each figure is the best of ``--runs`` timed runs of
``--batches`` batches (the median is printed too: this machine has slow phases).

Measured on the shared 2-core CPU (AVX-512/AMX), jax 0.10.2, torch 2.13.0, load average 2-3 from
other jobs: torch float32 12.0 frames/s best, jax float32 8.4 (0.70-0.77x), jax bfloat16 11.5
(0.96-0.98x); max |jax - torch| on the features 4.8e-6. The gap is attention: on XLA:CPU one
layer's attention at batch 32 takes about 140 ms against 24 ms for torch's fused
scaled_dot_product_attention, while the dense layers run faster than torch's.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

os.environ.setdefault("TRANSFORMERS_VERBOSITY", "error")

import jax
import numpy as np

from urbannav_jax.encoders import ImagePreprocess, load_vision_encoder

MEAN = np.array([0.485, 0.456, 0.406], np.float32)
STD = np.array([0.229, 0.224, 0.225], np.float32)


def timed_interleaved(contenders: dict[str, Callable[[], object]], frames_per_call: int,
                      runs: int) -> dict[str, list[float]]:
    """Frames per second of each contender per round, after one untimed warmup call each.

    Each round times every contender once, so a slow phase of the shared machine hits them all
    alike and the per-round ratios stay meaningful.
    """
    for fn in contenders.values():
        fn()
    rates: dict[str, list[float]] = {name: [] for name in contenders}
    for _ in range(runs):
        for name, fn in contenders.items():
            start = time.perf_counter()
            fn()
            rates[name].append(frames_per_call / (time.perf_counter() - start))
    return rates


def bench_pipeline(args: argparse.Namespace) -> None:
    """frames/s of ``extract()`` from JPEGs to a finished store (see the module docstring)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from official_fixtures import make_official_dataset
    from tiny_checkpoints import write_tiny_clip_text, write_tiny_dinov2

    from urbannav_jax import extract as ex

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        fx = make_official_dataset(root / "ds", n_traj=args.trajectories, n_frames=args.frames_per_trajectory,
                                   seed=0, image_size=(360, 640))
        options = ex.ExtractOptions(
            data_dir=fx.data_dir, splits={"train": fx.split_files["train"]},
            text_encoder=write_tiny_clip_text(root / "clip"),
            vision_encoder=write_tiny_dinov2(root / "dino", hidden=args.hidden, layers=args.layers, heads=args.heads),
            out=root / "out", batch_size=args.batch_size, workers=args.workers, progress=False, restart=True,
            **({"frame_size": args.frames} if args.frames else {}))
        encoders = ex.load_encoders(options)
        n = fx.n_frames * args.trajectories
        print(f"extract(): {args.trajectories} trajectories x {fx.n_frames} frames of 360x640 JPEG, crop 350x630, "
              f"DINOv2 hidden {args.hidden}, {args.layers} layers, batch {encoders.vision.batch_size}, "
              f"{args.workers} workers, frames {args.frames or 'no'}; jax {jax.__version__}, {os.cpu_count()} CPUs")
        ex.extract(options, encoders=encoders, log=lambda _: None)  # compiles
        rates = []
        for _ in range(args.runs):
            (result,) = ex.extract(dataclasses.replace(options), encoders=encoders, log=lambda _: None).values()
            assert result.frames_encoded == n, (result.frames_encoded, n)
            rates.append(result.frames_per_s)
        print(f"pipeline: best {max(rates):.1f} frames/s, median {statistics.median(rates):.1f} "
              f"(min {min(rates):.1f}) over {args.runs} runs of {n} frames")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--batches", type=int, default=1, help="batches per timed run")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--image-size", type=int, default=224)
    ap.add_argument("--hidden", type=int, default=384)
    ap.add_argument("--layers", type=int, default=12)
    ap.add_argument("--heads", type=int, default=6)
    ap.add_argument("--pipeline", action="store_true", help="time extract() end to end instead (see above)")
    ap.add_argument("--trajectories", type=int, default=4, help="--pipeline: trajectories in the split")
    ap.add_argument("--frames-per-trajectory", type=int, default=32, help="--pipeline: frames per trajectory")
    ap.add_argument("--workers", type=int, default=2, help="--pipeline: decoding threads")
    ap.add_argument("--frames", type=int, default=None, help="--pipeline: also store SxS pixels (extract --frames)")
    args = ap.parse_args()
    if args.pipeline:
        bench_pipeline(args)
        return

    import torch
    from transformers import Dinov2Config, Dinov2Model

    torch.manual_seed(0)
    config = Dinov2Config(hidden_size=args.hidden, num_hidden_layers=args.layers, num_attention_heads=args.heads,
                          patch_size=14, image_size=518)
    model = Dinov2Model(config).eval()
    n = args.batch_size * args.batches
    frames = np.random.default_rng(0).integers(0, 256, (n, args.image_size, args.image_size, 3), dtype=np.uint8)

    print(f"DINOv2 hidden {args.hidden}, {args.layers} layers, {args.heads} heads, patch 14, "
          f"{args.image_size}x{args.image_size}, batch {args.batch_size}, {args.batches} batches x {args.runs} runs")
    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind} ({jax.device_count()} device), "
          f"torch {torch.__version__} with {torch.get_num_threads()} threads, {os.cpu_count()} CPUs")

    def torch_extract() -> np.ndarray:
        outs = []
        with torch.inference_mode():
            for start in range(0, n, args.batch_size):
                u8 = torch.from_numpy(frames[start : start + args.batch_size])
                x = (u8.permute(0, 3, 1, 2).float() / 255.0 - mean) / std
                outs.append(model(pixel_values=x).pooler_output.numpy())
        return np.concatenate(outs)

    mean, std = torch.from_numpy(MEAN)[:, None, None], torch.from_numpy(STD)[:, None, None]
    contenders: dict[str, Callable[[], object]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        model.save_pretrained(tmp)
        for dtype in ("float32", "bfloat16"):
            enc = load_vision_encoder(tmp, dtype=dtype, batch_size=args.batch_size,
                                      preprocess=ImagePreprocess(resize=None, crop=None))
            contenders[f"jax {dtype}"] = lambda enc=enc: enc.encode(frames)
    contenders["torch float32"] = torch_extract
    reference = contenders["jax float32"]()
    print(f"max |jax float32 - torch float32| on these frames: {np.abs(reference - torch_extract()).max():.2e}")

    rates = timed_interleaved(contenders, n, args.runs)
    base = rates["torch float32"]
    for name, r in rates.items():
        ratios = [a / b for a, b in zip(r, base)]
        print(f"{name:>14}: best {max(r):7.1f} frames/s, median {statistics.median(r):7.1f} "
              f"(min {min(r):.1f}); vs torch float32: best/best {max(r) / max(base):.2f}x, "
              f"median per-round ratio {statistics.median(ratios):.2f}x")


if __name__ == "__main__":
    main()
