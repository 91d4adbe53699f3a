"""Run directory -> self-describing policy bundle a robot loads without the training code.

    python -m urbannav_jax.export RUN_DIR OUT_DIR [--platforms cpu,cuda,tpu] [--no-onnx] [--precision bfloat16]
                                  [--jax-params arguments|baked] [--vision-encoder DIR] [--text-encoder DIR]

The bundle format lives in urbannav_jax/runtime/bundle.py; load it with ``urbannav_jax.runtime.load``.
"""

from __future__ import annotations

import argparse

from urbannav_jax.errors import ArgumentParser
from urbannav_jax.export.bundle_writer import PLATFORMS, PRECISIONS, ExportError, ExportResult, export_bundle

__all__ = ["ExportError", "ExportResult", "export_bundle", "main"]


def build_parser(prog: str = "urbannav export") -> argparse.ArgumentParser:
    p = ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    p.add_argument("run_dir", help="a finished run directory (config.yaml, params.safetensors)")
    p.add_argument("out_dir", help="the bundle directory to write (an existing bundle is replaced)")
    p.add_argument("--platforms", default="cpu",
                   help=f"comma-separated jax.export platforms, of {', '.join(PLATFORMS)} (cpu is always included)")
    p.add_argument("--no-onnx", action="store_true", help="skip policy.onnx (needs jax2onnx otherwise)")
    p.add_argument("--precision", choices=PRECISIONS, default=None,
                   help="params and compute dtype (default: the run's model.dtype)")
    p.add_argument("--jax-params", choices=("arguments", "baked"), default="arguments",
                   help="arguments: policy.jaxexport takes params.safetensors (new params reuse it); baked: the "
                        "weights are constants inside it, which then takes the inputs alone")
    p.add_argument("--vision-encoder", default=None,
                   help="DINOv2 checkpoint dir to export (default: the one the training store's extraction recorded)")
    p.add_argument("--text-encoder", default=None,
                   help="CLIP text checkpoint dir to export (default: the one the store's extraction recorded)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    platforms = tuple(p.strip() for p in args.platforms.split(",") if p.strip())
    result = export_bundle(args.run_dir, args.out_dir, platforms=platforms, onnx=not args.no_onnx,
                           precision=args.precision, vision_encoder=args.vision_encoder,
                           text_encoder=args.text_encoder, jax_params=args.jax_params)
    files = result.manifest["files"]
    print(f"wrote {result.out_dir}: {', '.join(sorted(files))}")
    for kind, diff in result.manifest["example"]["max_abs_diff_at_export"].items():
        print(f"  {kind}: max |output - training apply| on the example batch = {diff:.2e}")
    features = result.manifest["features"]
    encoders = result.manifest["encoders"]
    print(f"  features: {features['kind']}; encoders in the bundle: {', '.join(encoders) or 'none'}")
    return 0
