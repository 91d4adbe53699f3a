"""One vmapped program for 8 configurations against 8 sequential runs, small dims (configs/small.yaml).

    python benchmarks/sweep.py                      # 300 steps a member, 2 repeats
    python benchmarks/sweep.py --steps 100 --repeats 3

Both sides train the same 8 members (loss.w_ori=1,5 x loss.w_hall=0,0.1 x train.seed=0,1) with the
real commands: ``sweep.run_sweep`` once, then ``loop.train_and_evaluate`` on each member's own
config.yaml, one after the other in this process (so the sequential side pays no interpreter or
import start-up: the ratio is conservative). Scoring is left out of both (no validation split, no
eval splits): it is the same per-member work either way and is not what the sweep changes.

Reported per repeat: wall time of each side, the sweep's compile and per-step time against one
run's (per-step time from the logged samples_per_s, which excludes compilation), and the load
average before and after. The machine is shared: the best repeat and the spread are printed.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from urbannav_jax import config as config_lib
from urbannav_jax.training import experiment, loop, sweep

GRID = ["loss.w_ori=1,5", "loss.w_hall=0,0.1", "train.seed=0,1"]
CONFIG = Path(__file__).resolve().parent.parent / "configs" / "small.yaml"


def loadavg() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def step_ms(run_path: Path, batch_size: int) -> float:
    """Median per-step time over the logged train windows after the first (which includes warm-up)."""
    rates = [r["samples_per_s"] for r in map(json.loads, (run_path / "metrics.jsonl").open()) if r["split"] == "train"]
    rates = rates[1:] or rates
    return 1e3 * batch_size / statistics.median(rates)


def one_repeat(work: Path, steps: int, log_every: int) -> dict:
    common = [f"train.steps={steps}", f"train.log_every={log_every}", "train.eval_every=0", "train.progress=false",
              "data.val_fraction=0", "data.eval_splits=[]", "eval.baselines=[]", "train.controls=[]",
              f"train.run_dir={work}", "train.name=bench"]
    load0 = loadavg()
    t0 = time.perf_counter()
    out = sweep.run_sweep(CONFIG, common + GRID, progress=False)
    sweep_wall = time.perf_counter() - t0
    members = [Path(m["run"]) for m in out["members"].values()]
    batch = config_lib.load_config(members[0] / "config.yaml").train.batch_size
    sweep_step = step_ms(members[0], batch)

    t0 = time.perf_counter()
    seq_steps, seq_setup = [], []
    for path in members:
        cfg = config_lib.load_config(path / "config.yaml", [f"train.run_dir={work / 'sequential'}"])
        t1 = time.perf_counter()
        loop.train_and_evaluate(cfg, progress=False)
        seq_steps.append(step_ms(loop.run_path(cfg), batch))
        # what a run spends outside its steps: setup + compile + saving
        seq_setup.append(time.perf_counter() - t1 - steps * seq_steps[-1] / 1e3)
    seq_wall = time.perf_counter() - t0
    return {"members": len(members), "steps": steps, "sweep_wall_s": sweep_wall, "sequential_wall_s": seq_wall,
            "ratio": seq_wall / sweep_wall, "sweep_compile_s": out["timing"]["compile_s"],
            "sweep_setup_s": out["timing"]["setup_s"], "sweep_init_s": out["timing"].get("init_s", float("nan")),
            "sweep_step_ms": sweep_step,
            "run_step_ms": statistics.median(seq_steps), "run_overhead_s": statistics.median(seq_setup),
            "step_ratio": len(members) * statistics.median(seq_steps) / sweep_step,
            "load_before": load0, "load_after": loadavg()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--log-every", type=int, default=50)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--out", type=Path, default=None, help="write the repeats as JSON here")
    args = p.parse_args()
    experiment.ensure_data(config_lib.load_config(CONFIG))
    repeats = []
    for i in range(args.repeats):
        work = Path(tempfile.mkdtemp(prefix="bench_sweep_"))
        try:
            r = one_repeat(work, args.steps, args.log_every)
        finally:
            shutil.rmtree(work, ignore_errors=True)
        repeats.append(r)
        print(f"repeat {i}: " + json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in r.items()}),
              flush=True)
    ratios = [r["ratio"] for r in repeats]
    best = max(repeats, key=lambda r: r["ratio"])
    print(f"\n{best['members']} members x {args.steps} steps, configs/small.yaml, {os.cpu_count()} CPUs")
    print(f"wall-time ratio (8 sequential / 1 sweep): best {best['ratio']:.2f}x, spread {min(ratios):.2f}-"
          f"{max(ratios):.2f}x over {len(ratios)} repeats")
    print(f"best repeat: sweep {best['sweep_wall_s']:.1f} s (setup {best['sweep_setup_s']:.1f} s of which member "
          f"init {best['sweep_init_s']:.1f} s, compile "
          f"{best['sweep_compile_s']:.1f} s, {best['sweep_step_ms']:.1f} ms/step for all members) vs sequential "
          f"{best['sequential_wall_s']:.1f} s ({best['run_step_ms']:.1f} ms/step, {best['run_overhead_s']:.1f} s "
          f"setup+compile+save per run); per-step throughput ratio {best['step_ratio']:.2f}x; "
          f"load {best['load_before']} -> {best['load_after']}")
    if args.out:
        args.out.write_text(json.dumps(repeats, indent=2))


if __name__ == "__main__":
    main()
