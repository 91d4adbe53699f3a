"""Throughput of the whole compiled train step (forward, backward, optimizer), beside the authors'
PyTorch step and this machine's peak matmul rate, measured in the same run.

    python benchmarks/train_step.py --fusion mlp --dims official --batch 16 64 --precision f32 bf16 --torch \\
        --json /tmp/train_step.json                       # the table against the authors' step
    python benchmarks/train_step.py --batch 16 --precision bf16 --breakdown   # where the step's time goes
    python benchmarks/train_step.py --dims main --batch 64 --precision f32 --breakdown   # the main job's step
    python benchmarks/train_step.py --dims main --batch 64 --precision f32 --profile /tmp/prof  # an xprof trace

The step is the training program's own: ``loop.init_train_state``, ``optim.make_optimizer`` and
``loop.compile_train_step`` on ``train.precision`` (the config key), fed a fresh device batch per
step as the loop feeds it (state and batch are donated). ``--breakdown`` also times the loss
forward alone, forward+backward (value and grad), and the optimizer update alone (``tx.update``
+ ``apply_updates`` on a gradient-shaped tree) beside its memory-bandwidth floor: AdamW reads the
params, gradients and both moments and writes params and moments, seven array passes, timed here
as 3.5 x one jitted ``x * a + b`` pass (one read, one write) over a params-shaped tree; a global-norm
clip adds one more read of the gradients. ``--dims main`` is the main job's step: ``configs/small.yaml``
on the embedded benchmark's feature widths. ``--torch`` times the authors' module
(``tests/authors_torch_models.py``) with their losses and ``torch.optim.AdamW`` (fused when this
torch has it, else foreach), float32 and under ``torch.autocast(bfloat16)``.

A shared CPU has slow phases, so all configurations are built first and then timed in
``--repeats`` rounds of ``--iters`` steps, each round visiting every configuration, ours then
theirs; the best round is reported with the spread (worst round) and ``/proc/loadavg`` before
and after. FLOPs are XLA's count for the
compiled step (``cost_analysis``); "peak" is a 2048^3 matmul in float32 and in bfloat16.
``--profile DIR`` writes a ``jax.profiler`` trace of a few steps of each case into DIR (open it with
``xprof --logdir DIR``; the step's named scopes are those of ``training/profiling.py``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from urbannav_jax import (  # noqa: E402
    atomic,
    distributed,  # noqa: E402
    host_memory,
)
from urbannav_jax import config as config_lib  # noqa: E402
from urbannav_jax.data.batch import Batch  # noqa: E402
from urbannav_jax.models import policy  # noqa: E402
from urbannav_jax.training import loop, losses, optim  # noqa: E402

CONTEXT = PRED = 8
IMAGE_SIZE = 224
# (model overrides, D_v, D_t). official: the authors' run (63.2M parameters with fusion=mlp).
DIMS = {
    "official": (dict(attn_dim=1024, num_layers=4, num_heads=8), 1024, 512),
    "small": (dict(attn_dim=256, num_layers=2, num_heads=4), 384, 512),
    # the main job: configs/small.yaml (its model, losses and optimizer) on the embedded benchmark's widths
    "main": ({}, 768, 512),
}
MAIN_CONFIG = ROOT / "configs" / "small.yaml"
FUSIONS = ("film", "mlp", "film_image", "cross_attention")
TORCH_MODELS = {"mlp": "AuthorsMLP", "cross_attention": "AuthorsCrossAttention", "film_image": "AuthorsFiLM"}


def random_batch(b: int, d_v: int, d_t: int, *, image: bool, seed: int = 0) -> Batch:
    """A host batch with the loader's dtypes (float16 features, float32 poses)."""
    r = np.random.default_rng(seed)
    return Batch(
        obs=r.normal(size=(b, CONTEXT, d_v)).astype(np.float16),
        future=r.normal(size=(b, PRED, d_v)).astype(np.float16),
        text=r.normal(size=(b, d_t)).astype(np.float16),
        past=np.cumsum(r.normal(size=(b, CONTEXT, 2)), axis=1).astype(np.float32),
        waypoints=np.cumsum(r.normal(size=(b, PRED, 2)) + [1.0, 0.0], axis=1).astype(np.float32),
        arrived=(r.random(b) < 0.3).astype(np.float32),
        goal=np.zeros((b, 2), np.float32),
        step_scale=np.ones(b, np.float32),
        weight=np.ones(b, np.float32),
        index=np.arange(b, dtype=np.int64),
        image=r.integers(0, 256, (b, IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8) if image else None,
    )


def make_config(fusion: str, dims: str, batch: int, precision: str, cpu_fusions: str | None = None
                ) -> config_lib.Config:
    model, _, _ = DIMS[dims]
    overrides = [f"model.{k}={v}" for k, v in model.items()]
    overrides += [f"train.batch_size={batch}", f"train.precision={precision}"]
    overrides += [f"train.cpu_fusions={cpu_fusions}"] if cpu_fusions else []
    if dims == "main":  # the main job's own model: its fusion is the config's
        return config_lib.load_config(MAIN_CONFIG, overrides)
    return config_lib.load_config(None, overrides + [f"model.fusion={fusion}"])


# ----------------------------------------------------------------------------- ours


@dataclasses.dataclass
class OurStep:
    """The compiled train step of one configuration and what it takes to feed it."""

    name: str
    cfg: config_lib.Config
    batch: int
    compiled: Any
    state: Any
    host_batch: Batch
    key: jax.Array
    data_sharding: Any
    compile_s: float
    flops: float
    params: int
    tx: Any

    def window(self, iters: int) -> float:
        batches = [distributed.to_global(self.host_batch, self.data_sharding) for _ in range(iters)]
        jax.block_until_ready(batches)
        t0 = time.perf_counter()
        state = self.state
        for b in batches:
            state, metrics = self.compiled(state, b, self.key)
        jax.block_until_ready((state, metrics))
        self.state = state
        return time.perf_counter() - t0


def step_flops(compiled) -> float:
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):  # older jax: one dict per computation
        cost = cost[0]
    return float(cost.get("flops", float("nan"))) if cost else float("nan")


def build_ours(fusion: str, dims: str, batch: int, precision: str, feature_dims: tuple[int, int] | None = None,
               cpu_fusions: str | None = None) -> OurStep:
    """The training program's step for these dims; ``feature_dims`` (D_v, D_t) replaces the dims' own,
    ``cpu_fusions`` the config's ``train.cpu_fusions``."""
    cfg = make_config(fusion, dims, batch, precision, cpu_fusions)
    d_v, d_t = feature_dims or DIMS[dims][1:]
    host = random_batch(batch, d_v, d_t, image=policy.reads_pixels(cfg.model))
    mesh = distributed.make_mesh(fsdp=cfg.train.fsdp)
    data_sharding = distributed.batch_sharded(mesh)
    tx = optim.make_optimizer(cfg.optim, 10_000)
    state = loop.init_train_state(jax.random.key(0), host, cfg.model, tx, mesh)  # as train_and_evaluate does
    key = jax.random.key(1)
    t0 = time.perf_counter()
    compiled = loop.compile_train_step(cfg, tx, mesh, state, host, key)
    compile_s = time.perf_counter() - t0
    step = OurStep(f"jax {precision}", cfg, batch, compiled, state, host, key, data_sharding, compile_s,
                   step_flops(compiled), policy.count_params(state.params), tx)
    step.window(2)  # warm-up
    return step


def breakdown_calls(step: OurStep) -> dict[str, Callable[[], Any]]:
    """Jitted pieces of the step: the loss forward, value-and-grad, and the optimizer update alone."""
    cfg, state = step.cfg, step.state
    batch = jax.device_put(step.host_batch)
    # Own copies: the step donates its state, so the live one's buffers are gone after every step.
    params, stats, opt_state = jax.tree.map(jnp.copy, (state.params, state.batch_stats, state.opt_state))
    rng = jax.random.key(2)

    def loss(p):
        out = policy.apply({"params": p, "batch_stats": stats}, batch, cfg.model, train=True, rng=rng)
        return losses.compute_losses(out, batch, cfg.loss)[0]

    forward = jax.jit(loss)
    fwd_bwd = jax.jit(jax.value_and_grad(loss))
    grads = jax.tree.map(lambda p: jnp.full_like(p, 1e-3), params)

    # The update and the floor's pass donate what they overwrite, as the step does: without it each
    # call also allocates (and page-faults) a fresh params-sized tree, which is no part of the update.
    update = jax.jit(lambda p, o, g: (lambda u, o: (optax.apply_updates(p, u), o))(*step.tx.update(g, o, p)),
                     donate_argnums=(0, 1))
    one_pass = jax.jit(lambda x: jax.tree.map(lambda a: a * 1.0001 + 1e-6, x), donate_argnums=0)  # 1 read + 1 write
    live = {"update": (jax.tree.map(jnp.copy, params), opt_state), "pass": jax.tree.map(jnp.copy, params)}

    def run_update():
        live["update"] = update(*live["update"], grads)
        return live["update"]

    def run_pass():
        live["pass"] = one_pass(live["pass"])
        return live["pass"]

    calls = {"forward": lambda: forward(params), "forward+backward": lambda: fwd_bwd(params),
             "optimizer update": run_update, "one pass": run_pass}
    for fn in calls.values():
        jax.block_until_ready(fn())
    return calls


def time_call(fn: Callable[[], Any], iters: int) -> float:
    t0 = time.perf_counter()
    for _ in range(iters):
        out = fn()
    jax.block_until_ready(out)
    return time.perf_counter() - t0


# ----------------------------------------------------------------------------- theirs


@dataclasses.dataclass
class TorchStep:
    name: str
    batch: int
    run: Callable[[int], float]
    params: int
    optimizer: str


def build_torch(fusion: str, dims: str, batch: int, precision: str) -> TorchStep | None:
    """The authors' module, losses and AdamW on this machine; None when torch or the module is absent."""
    try:
        import torch
    except ImportError:
        return None
    if fusion not in TORCH_MODELS or dims == "main":  # the authors have no counterpart of the main job's model
        return None
    sys.path.insert(0, str(ROOT / "tests"))
    import authors_torch_models as authors

    model_dims, d_v, d_t = DIMS[dims]
    a = model_dims["attn_dim"]
    if a != d_v:
        return None  # the authors' decoder reads tokens x D_v: their model needs attn_dim == D_v
    torch.manual_seed(0)
    model = getattr(authors, TORCH_MODELS[fusion])(d_v, d_t, a, model_dims["num_layers"], model_dims["num_heads"],
                                                   4, CONTEXT, PRED)
    model.train()
    try:
        opt, kind = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=1e-2, fused=True), "fused"
    except (RuntimeError, TypeError):
        opt, kind = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=1e-2, foreach=True), "foreach"
    host = random_batch(batch, d_v, d_t, image=fusion == "film_image")
    obs = torch.from_numpy(host.obs.astype(np.float32))
    future = torch.from_numpy(host.future.astype(np.float32))
    text = torch.from_numpy(host.text.astype(np.float32))
    past = torch.from_numpy(host.past)
    way = torch.from_numpy(host.waypoints)
    arrived = torch.from_numpy(host.arrived)[:, None]
    image = torch.from_numpy(host.image).permute(0, 3, 1, 2).float() / 255 if host.image is not None else None
    autocast = precision == "bf16"

    def one_step():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            wp, arr, feats = model(text, obs, image, past)
        # Their losses (docs/REFERENCE.md, "Losses"), in float32: L1 waypoints, cosine orientation
        # of consecutive steps, BCE arrival, MSE hallucination.
        wp, arr, feats = wp.float(), arr.float(), feats.float()
        reg = torch.nn.functional.l1_loss(wp, way)
        d_wp, d_gt = torch.diff(wp, dim=1), torch.diff(way, dim=1)
        ori = (1 - torch.nn.functional.cosine_similarity(d_wp, d_gt, dim=-1)).mean()
        arr_loss = torch.nn.functional.binary_cross_entropy_with_logits(arr, arrived)
        hall = torch.nn.functional.mse_loss(feats[:, :PRED], future[:, :feats.shape[1]])
        total = reg + 5.0 * ori + arr_loss + 0.1 * hall
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        return total

    def run(iters: int) -> float:
        t0 = time.perf_counter()
        for _ in range(iters):
            loss = one_step()
        loss.item()
        return time.perf_counter() - t0

    run(2)  # warm-up: allocator, oneDNN primitives
    n = sum(p.numel() for p in model.parameters())
    return TorchStep(f"torch {precision}" + (" (autocast)" if autocast else ""), batch, run, n, kind)


# ----------------------------------------------------------------------------- peak


def peak_matmul_flops(n: int = 2048, repeats: int = 5) -> dict[str, float]:
    out = {}
    for name, dtype in (("f32", jnp.float32), ("bf16", jnp.bfloat16)):
        x = jax.random.normal(jax.random.key(0), (n, n), dtype)
        y = jax.random.normal(jax.random.key(1), (n, n), dtype)
        mm = jax.jit(lambda a, b: jnp.dot(a, b, preferred_element_type=jnp.float32))
        jax.block_until_ready(mm(x, y))
        best = min(time_call(lambda mm=mm, x=x, y=y: mm(x, y), 3) / 3 for _ in range(repeats))
        out[name] = 2 * n ** 3 / best
    return out


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown CPU"


def loadavg() -> str:
    try:
        return Path("/proc/loadavg").read_text().split(" ", 3)[:3].__str__()
    except OSError:
        return "n/a"


# ----------------------------------------------------------------------------- main


def summarise(times_s: list[float], iters: int, batch: int) -> dict[str, float]:
    rates = [iters * batch / t for t in times_s]
    return {"samples_s": max(rates), "samples_s_worst": min(rates), "step_ms": 1e3 * min(times_s) / iters,
            "step_ms_worst": 1e3 * max(times_s) / iters}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fusion", default="mlp", choices=FUSIONS)
    ap.add_argument("--dims", default="official", choices=list(DIMS))
    ap.add_argument("--cpu-fusions", choices=sorted(loop.CPU_FUSIONS),
                    help="train.cpu_fusions for the step (default: the config's own)")
    ap.add_argument("--batch", type=int, nargs="+", default=[16, 64])
    ap.add_argument("--precision", nargs="+", default=["f32", "bf16"], choices=["f32", "bf16"])
    ap.add_argument("--iters", type=int, default=5, help="steps per timed round")
    ap.add_argument("--repeats", type=int, default=5, help="timed rounds (best reported, worst as spread)")
    ap.add_argument("--breakdown", action="store_true", help="also time forward, forward+backward, optimizer")
    ap.add_argument("--torch", action="store_true", help="also time the authors' PyTorch step, alternating")
    ap.add_argument("--json", type=Path, help="write the results here (atomically)")
    ap.add_argument("--profile", type=Path, help="write a jax.profiler trace of each case's step here")
    ap.add_argument("--system-malloc", action="store_true",
                    help="keep glibc's allocator as it is; by default the benchmark re-executes itself with "
                         "huge pages, as the training commands do (urbannav_jax/host_memory.py), both sides alike")
    args = ap.parse_args(argv)
    if args.system_malloc:
        os.environ[host_memory.OPT_OUT] = "1"
    elif argv is None:
        host_memory.reexec_with_huge_pages()

    load_before = loadavg()
    peak = peak_matmul_flops()
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {cpu_model()}, {os.cpu_count()} CPU cores; "
          f"loadavg {load_before}; GLIBC_TUNABLES={os.environ.get('GLIBC_TUNABLES', '')!r}")
    print(f"peak matmul (2048^3): f32 {peak['f32'] / 1e9:,.0f} GFLOP/s, bf16 {peak['bf16'] / 1e9:,.0f} GFLOP/s")
    cases = []
    for b in args.batch:
        for prec in args.precision:
            ours = build_ours(args.fusion, args.dims, b, prec, cpu_fusions=args.cpu_fusions)
            theirs = build_torch(args.fusion, args.dims, b, prec) if args.torch else None
            parts = breakdown_calls(ours) if args.breakdown else {}
            cases.append((ours, theirs, parts, {"ours": [], "theirs": [], **{k: [] for k in parts}}))
    for _ in range(args.repeats):  # every case and both sides in each round: a slow phase hits all of them
        for ours, theirs, parts, times in cases:
            times["ours"].append(ours.window(args.iters))
            if theirs is not None:
                times["theirs"].append(theirs.run(args.iters))
            for k, fn in parts.items():
                times[k].append(time_call(fn, args.iters))
    if args.profile:
        for ours, _, _, _ in cases:
            with jax.profiler.trace(str(args.profile)):
                ours.window(args.iters)
        print(f"profile of {args.iters} steps per case written to {args.profile} (xprof --logdir {args.profile})")
    peak_after = peak_matmul_flops()
    peak = {k: max(v, peak_after[k]) for k, v in peak.items()}
    rows = []
    for ours, theirs, parts, times in cases:
        b, prec = ours.batch, ours.cfg.train.precision
        row = {"fusion": ours.cfg.model.fusion, "dims": args.dims, "batch": b, "precision": prec, "params": ours.params,
               "compile_s": ours.compile_s, "flops_per_step": ours.flops, **summarise(times["ours"], args.iters, b)}
        row["flop_s"] = ours.flops / (row["step_ms"] / 1e3)
        row["peak_fraction"] = row["flop_s"] / peak[prec]
        row["breakdown_ms"] = {k: 1e3 * min(times[k]) / args.iters for k in parts}
        if parts:
            clip = ours.cfg.optim.grad_clip > 0
            row["optimizer_floor_ms"] = row["breakdown_ms"].pop("one pass") * (4.0 if clip else 3.5)
        if theirs is not None:
            t = summarise(times["theirs"], args.iters, b)
            row["torch"] = {"name": theirs.name, "optimizer": theirs.optimizer, "params": theirs.params, **t}
            row["ratio"] = row["samples_s"] / t["samples_s"]
        rows.append(row)
    load_after = loadavg()
    print(f"\nloadavg before {load_before}, after {load_after}; best of {args.repeats} rounds x {args.iters} steps; "
          f"peak (best of start and end) f32 {peak['f32'] / 1e9:,.0f}, bf16 {peak['bf16'] / 1e9:,.0f} GFLOP/s")
    print_table(rows)
    if args.json:
        payload = {"jax": jax.__version__, "cpu": cpu_model(), "cpu_cores": os.cpu_count(),
                   "loadavg_before": load_before, "loadavg_after": load_after, "peak_matmul_flop_s": peak,
                   "glibc_tunables": os.environ.get("GLIBC_TUNABLES", ""),
                   "iters": args.iters, "repeats": args.repeats, "results": rows}
        atomic.write_text(args.json, json.dumps(payload, indent=2))


def print_table(rows: list[dict]) -> None:
    print("| fusion | dims | B | precision | ours samples/s (worst) | step ms | GFLOP/step | GFLOP/s (of peak) "
          "| authors' samples/s (worst) | ratio |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        t = r.get("torch")
        theirs = f"{t['samples_s']:.1f} ({t['samples_s_worst']:.1f})" if t else "-"
        ratio = f"{r['ratio']:.2f}x" if t else "-"
        print(f"| {r['fusion']} | {r['dims']} | {r['batch']} | {r['precision']} | {r['samples_s']:.1f} "
              f"({r['samples_s_worst']:.1f}) | {r['step_ms']:.1f} | {r['flops_per_step'] / 1e9:.1f} | "
              f"{r['flop_s'] / 1e9:,.0f} ({100 * r['peak_fraction']:.0f}%) | {theirs} | {ratio} |")
    if any(r["breakdown_ms"] for r in rows):
        print("\n| B | precision | forward ms | forward+backward ms | optimizer update ms | its bandwidth floor ms "
              "(ratio) | whole step ms |")
        print("|---|---|---|---|---|---|---|")
        for r in rows:
            if r["breakdown_ms"]:
                bd, floor = r["breakdown_ms"], r["optimizer_floor_ms"]
                print(f"| {r['batch']} | {r['precision']} | {bd['forward']:.1f} | {bd['forward+backward']:.1f} | "
                      f"{bd['optimizer update']:.1f} | {floor:.1f} ({bd['optimizer update'] / floor:.2f}x) | "
                      f"{r['step_ms']:.1f} |")


if __name__ == "__main__":
    main()
