"""``urbannav benchmark``: the plan, the intervals, interval cells, plan refusal, scaling outputs,
and (slow) a tiny benchmark end to end that a rerun finishes without training."""

import csv
import io
import json
import math

import numpy as np
import pytest

from urbannav_jax import cli, tables
from urbannav_jax.benchmark import intervals, report, runner, scaling
from urbannav_jax.benchmark import plan as plan_lib
from urbannav_jax.benchmark.plan import BenchmarkError, build_plan, select
from urbannav_jax.tables import Estimate

SMALL = cli.DEFAULT_CONFIG


def _plan(tmp_path, steps=10, seeds=3, overrides=(), n=100):
    return build_plan(SMALL, list(overrides), steps=steps, seeds=seeds, out=tmp_path / "bench", train_trajectories=n)


# ----------------------------------------------------------------------------- the plan


def test_plan_jobs_ids_overrides_and_the_shared_urbannav_job(tmp_path):
    plan = _plan(tmp_path)
    ids = [j.job_id for j in plan.jobs]
    assert len(ids) == len(set(ids)) == 3 * (5 + 3 + 4)  # Table 1 methods, ablations, fractions; UrbanNav once
    assert ids[:5] == ["urbannav-s0", "vint_clip-s0", "nomad_clip-s0", "lelan-s0", "text_blind-s0"]
    assert {"ablate-no_film-s2", "ablate-no_hallucination-s1", "ablate-neither-s0", "scale-0.4-s0"} <= set(ids)
    ours = plan.job("urbannav-s1")
    assert ours.parts == ("table1", "table3", "scaling", "closed_loop") and ours.overrides == ()
    for j in plan.jobs:
        c = j.cfg
        assert (c.train.name, c.train.run_dir, c.train.seed) == (j.job_id, str(tmp_path / "bench" / "runs"), j.seed)
        assert (c.train.steps, c.train.eval_every, c.train.controls, c.eval.baselines) == (10, 10, (), ())
        assert c.model.fusion == "film" and c.model.attn_dim == 128  # configs/small.yaml underneath
    vint = plan.job("vint_clip-s2").cfg.model
    assert (vint.policy, vint.baseline.dim, vint.baseline.layers) == ("vint_clip", 128, 2)  # SMALL_OVERRIDES
    assert plan.job("lelan-s0").cfg.model.baseline.lelan_channels == 64
    assert plan.job("urbannav-s0").cfg.model.baseline.dim == 0  # sizes only for the baselines
    assert plan.job("text_blind-s0").cfg.train.text_blind
    flags = {v: (plan.job(f"{v}-s0").cfg.model.film, plan.job(f"{v}-s0").cfg.model.hallucination)
             for v in ("ablate-no_hallucination", "ablate-no_film", "ablate-neither")}
    assert flags == {"ablate-no_hallucination": (True, False), "ablate-no_film": (False, True),
                     "ablate-neither": (False, False)}
    sizes = {j.fraction: j.cfg.data.max_train_trajectories for j in plan.jobs if j.variant.startswith("scale-")}
    assert sizes == {0.2: 20, 0.4: 40, 0.6: 60, 0.8: 80}
    assert plan.job("urbannav-s0").cfg.data.max_train_trajectories == 0 and plan.job("urbannav-s0").trajectories == 100


def test_select_parts_and_variants(tmp_path):
    plan = _plan(tmp_path)
    assert [j.job_id for j in select(plan, ("closed_loop",))] == [
        "urbannav-s0", "vint_clip-s0", "nomad_clip-s0", "lelan-s0", "text_blind-s0"]
    t3 = {j.job_id for j in select(plan, ("table3",))}
    assert len(t3) == 12 and "urbannav-s2" in t3 and "vint_clip-s0" not in t3
    assert len(select(plan, ("scaling",), ("scale-0.2", "urbannav"))) == 6
    with pytest.raises(BenchmarkError, match="--only 'tabel1'"):
        select(plan, ("tabel1",))
    # a Table 1 baseline is in no Table 3 job: nothing to run is an error, not empty tables
    with pytest.raises(BenchmarkError, match="--only table3 --variants vint_clip: selects no job"):
        select(plan, ("table3",), ("vint_clip",))


def test_plan_refuses_keys_it_sets_per_job_and_counts_trajectories(tmp_path):
    with pytest.raises(BenchmarkError, match="train.seed per job"):
        _plan(tmp_path, overrides=["train.seed=3"])
    cfg = _plan(tmp_path).base
    assert plan_lib.count_train_trajectories(cfg.__class__(
        data=cfg.data.__class__(root=str(tmp_path)))) == int(480 * 0.9)  # the embedded benchmark, before it is built
    store = tmp_path / "d" / "urbannav_synth" / "train"
    store.mkdir(parents=True)
    (store / "manifest.json").write_text(json.dumps({"counts": {"trajectories": 50}}))
    c = cfg.__class__(data=cfg.data.__class__(root=str(tmp_path / "d"), val_fraction=0.2))
    assert plan_lib.count_train_trajectories(c) == 40


def test_dry_run_prints_the_plan_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "bench"
    assert runner.main(["--out", str(out), "--steps", "10", "--seeds", "1", "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert "jobs: 12 (120 training steps)" in text and "scale-0.8-s0" in text and "estimated time" in text
    assert not out.exists()


# ----------------------------------------------------------------------------- intervals


def test_t_quantiles_against_known_values():
    known = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 9: 2.262, 30: 2.042, 40: 2.021, 60: 2.000, 120: 1.980}
    for dof, t in known.items():
        assert intervals.t_975(dof) == pytest.approx(t, abs=6e-4), dof
    assert intervals.t_975(math.inf) == pytest.approx(1.95996, abs=1e-5)
    assert intervals.t_975(31) < intervals.t_975(30)  # the expansion joins the table monotonically
    with pytest.raises(ValueError):
        intervals.t_975(0)


def test_estimate_mean_half_width_and_the_one_seed_gap():
    e = intervals.estimate([1.0, 2.0, 3.0])
    assert e.mean == 2.0 and e.half_width == pytest.approx(4.3026527 / math.sqrt(3))
    one = intervals.estimate([8.88])
    assert one.mean == 8.88 and math.isnan(one.half_width)  # a gap, not zero
    assert intervals.estimate([1.0, math.nan, 3.0]).half_width == pytest.approx(12.7062047)  # NaN left out: n = 2
    assert math.isnan(intervals.estimate([]).mean)
    assert intervals.overlap(Estimate(1.0, 0.5), Estimate(1.8, 0.4)) is True
    assert intervals.overlap(Estimate(1.0, 0.1), Estimate(1.8, 0.4)) is False
    assert intervals.overlap(Estimate(1.0, math.nan), Estimate(1.8, 0.4)) is None


# ----------------------------------------------------------------------------- interval cells


ROWS = {"UrbanNav": {"test_seen": {"AOE": Estimate(8.884, 0.123), "MAOE": Estimate(14.6, math.nan), "ADE": 0.83,
                                   "MADE": 1.5},
                     "test_unseen": {m: Estimate(1.0, 0.01) for m in tables.METRICS}},
        "Constant velocity": {"test_seen": {"AOE": 10.0, "MAOE": 15.0, "ADE": 1.0, "MADE": 2.0}}}


def test_interval_cells_in_markdown_latex_and_csv():
    t = tables.table1(ROWS)
    md = tables.to_markdown(t).splitlines()
    assert md[2].startswith("| UrbanNav | 8.88 ± 0.12 | 14.60 ± – | 0.83 | 1.50 | 1.00 ± 0.01 |")
    assert md[3].startswith("| Constant velocity | 10.00 | 15.00 | 1.00 | 2.00 | – |")
    tex = tables.to_latex(t)
    assert r"UrbanNav & $8.88 \pm 0.12$ & $14.60 \pm$ -- & 0.83 &" in tex
    rows = list(csv.DictReader(io.StringIO(tables.to_csv(t))))
    assert list(rows[0])[:5] == ["method", "test_seen_AOE", "test_seen_AOE_ci95", "test_seen_MAOE",
                                 "test_seen_MAOE_ci95"]
    assert "test_seen_ADE_ci95" not in rows[0]  # a column of plain floats keeps one column
    ours, cv = rows
    assert (ours["test_seen_AOE"], ours["test_seen_AOE_ci95"], ours["test_seen_MAOE_ci95"]) == ("8.88", "0.12", "")
    assert (cv["test_seen_AOE"], cv["test_seen_AOE_ci95"], cv["test_unseen_AOE"]) == ("10.00", "", "")
    t3 = tables.to_markdown(tables.table3({"Neither": {"film": False, "hallucination": False,
                                                       "metrics": {"AOE": Estimate(9.5, 0.25)}}}))
    assert "| Neither | ✗ | ✗ | 9.50 ± 0.25 |" in t3


def test_ordering_line_and_overlapping_neighbours():
    def row(aoe, hw):
        return {"test_unseen": {"AOE": Estimate(aoe, hw)}}

    rows = {"UrbanNav": row(4.0, 0.1), "LeLaN": row(4.15, 0.1), "ViNT + CLIP": row(6.0, 0.2),
            "NoMaD + CLIP": row(5.0, 0.1)}
    lines = report.ordering_lines(rows)
    assert "does NOT hold" in lines[0] and "UrbanNav < LeLaN < ViNT + CLIP < NoMaD + CLIP" in lines[0]
    assert lines[1].endswith(": UrbanNav / LeLaN")
    rows["NoMaD + CLIP"] = row(7.0, math.nan)
    lines = report.ordering_lines(rows)
    assert lines[0].endswith("holds") and lines[2] == "no interval (one seed) for: ViNT + CLIP / NoMaD + CLIP"


def test_the_ordering_neighbours_get_a_paired_t_test_over_their_shared_seeds():
    def seeds(*aoe):
        return {s: {"test_unseen": {"AOE": v}} for s, v in enumerate(aoe)}

    # UrbanNav beats LeLaN by 1, 2 and 3 degrees on seeds 0-2: t = 2 / (1 / sqrt 3) with 2 dof, whose
    # two-sided p is 1 - t / sqrt(2 + t^2) in closed form; ViNT ran one seed only
    per_variant = {"urbannav": seeds(4.0, 4.0, 4.0), "lelan": seeds(5.0, 6.0, 7.0), "vint_clip": seeds(8.0)}
    lines, records = report.paired_seed_tests(per_variant)
    t = 2 / (1 / math.sqrt(3))
    assert records[0]["paired_t_p"] == pytest.approx(1 - t / math.sqrt(2 + t * t), rel=1e-9)
    assert records[0]["mean_difference"] == -2.0 and records[0]["seeds"] == 3
    assert lines[0] == f"UrbanNav vs LeLaN on test_unseen AOE: mean difference -2.00 over 3 shared seeds, paired " \
                       f"t-test p = {1 - t / math.sqrt(2 + t * t):.3g}"
    assert lines[1] == "LeLaN vs ViNT + CLIP on test_unseen AOE: 1 shared seed(s), no paired test"
    assert len(records) == 2  # NoMaD did not run: no pair with it


def test_the_tables_as_figures_read_back_panel_by_panel(tmp_path):
    pytest.importorskip("matplotlib")
    from types import SimpleNamespace

    import matplotlib.image

    from urbannav_jax.benchmark import figures
    from urbannav_jax.sim import significance

    blue, orange = np.array([0.122, 0.467, 0.706]), np.array([1.0, 0.498, 0.055])  # tab:blue, tab:orange

    def share(panel, colour):
        return float(np.mean(np.all(np.abs(panel - colour) < 0.06, axis=-1)))

    rows = {"UrbanNav": {"test_seen": {"AOE": Estimate(4.0, 0.2), "ADE": Estimate(0.44, 0.01)},
                        "test_unseen": {"AOE": Estimate(4.1, 0.3), "ADE": Estimate(0.45, 0.02)}},
            "Constant velocity": {"test_seen": {"AOE": 10.9, "ADE": 0.99}, "test_unseen": {"AOE": 10.8, "ADE": 0.98}}}
    img = matplotlib.image.imread(figures.table1_figure(tmp_path / "t1.png", rows))[..., :3]
    assert img.shape == (400, 1000, 3)
    for half in (img[:, :500], img[:, 500:]):  # AOE, ADE: a bar of each split in each panel
        assert share(half, blue) > 0.01 and share(half, orange) > 0.01
    rows3 = {"UrbanNav": {"film": True, "hallucination": True, "metrics": {"AOE": Estimate(4.1, 0.3),
                                                                          "ADE": Estimate(0.45, 0.02)}},
             "Neither": {"film": False, "hallucination": False, "metrics": {"AOE": Estimate(5.0, math.nan),
                                                                           "ADE": Estimate(0.5, math.nan)}}}
    img = matplotlib.image.imread(figures.table3_figure(tmp_path / "t3.png", rows3))[..., :3]
    assert img.shape == (380, 900, 3) and share(img[:, :450], blue) > 0.01 and share(img[:, 450:], blue) > 0.01

    eps = [SimpleNamespace(episode_id=f"e{i}", split="seen" if i < 4 else "unseen") for i in range(8)]
    results = [SimpleNamespace(method=m, episode_id=e.episode_id, success=(i % k == 0))
               for m, k in (("UrbanNav", 2), ("oracle", 1)) for i, e in enumerate(eps)]
    img = matplotlib.image.imread(figures.success_figure(tmp_path / "sr.png",
                                                         significance.compare(eps, results, "UrbanNav")))[..., :3]
    assert img.shape[0] == 400 and share(img, blue) > 0.01 and share(img, orange) > 0.01


def test_an_out_that_is_a_file_is_one_line_and_kept(tmp_path):
    (tmp_path / "afile").write_text("keep")
    with pytest.raises(BenchmarkError, match=r"^--out .*afile: is a file; expected the benchmark's output folder$"):
        runner.main(["--out", str(tmp_path / "afile"), "--steps", "2"])
    assert (tmp_path / "afile").read_text() == "keep"


# ----------------------------------------------------------------------------- plan.json refusal


def test_another_plan_against_the_same_out_is_refused_in_one_line_before_any_write(tmp_path):
    plan = _plan(tmp_path, n=432)
    path = plan.out / plan_lib.PLAN_FILE
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(plan_lib.plan_record(plan)))
    before = path.read_bytes()
    assert plan_lib.check_against_recorded(_plan(tmp_path, n=432)) is True  # the same plan
    assert runner.main(["--out", str(plan.out), "--steps", "10", "--only", "table3", "--dry-run"]) == 0  # a subset
    for argv, field in ((["--steps", "20"], "steps"), (["--steps", "10", "model.attn_dim=64"],
                                                       "base_config.model.attn_dim")):
        with pytest.raises(BenchmarkError) as e:
            runner.main(["--out", str(plan.out), *argv])
        msg = str(e.value)
        assert "\n" not in msg and str(path) in msg and f"another {field} " in msg, msg
    assert path.read_bytes() == before and sorted(p.name for p in plan.out.iterdir()) == ["plan.json"]
    assert plan_lib.check_against_recorded(_plan(tmp_path, n=432, overrides=["train.log_every=7"]))  # resumable


# ----------------------------------------------------------------------------- scaling outputs


def _fake_results(plan, shift=0.0):
    out = {}
    for j in plan.jobs:
        if "scaling" in j.parts:
            v = 10.0 - j.fraction * 4 + j.seed * 0.5 + shift
            out[j.job_id] = {"splits": {s: {"exact": {"AOE": v + k, "MAOE": 2 * v, "ADE": v / 10, "MADE": v / 5}}
                                        for k, s in enumerate(("test_seen", "test_unseen"))}}
    return out


def test_scaling_csv_and_figure_from_fake_results(tmp_path):
    plan = _plan(tmp_path, seeds=2, n=50)
    recs = scaling.records(plan, list(plan.jobs), _fake_results(plan), "exact")
    rows = list(csv.DictReader(io.StringIO(scaling.to_csv(recs, plan.seeds))))
    assert list(rows[0]) == ["fraction", "trajectories", "split", "metric", "mean", "ci_low", "ci_high",
                             "seed_0", "seed_1"]
    assert len(rows) == 5 * 2 * 2 and [r["fraction"] for r in rows[::4]] == ["0.2", "0.4", "0.6", "0.8", "1"]
    first = rows[0]
    assert (first["trajectories"], first["split"], first["metric"]) == ("10", "test_seen", "AOE")
    assert (float(first["seed_0"]), float(first["seed_1"]), float(first["mean"])) == (9.2, 9.7, 9.45)
    half = 12.7062047 * (0.5 / math.sqrt(2)) / math.sqrt(2)  # t(0.975, 1) * s / sqrt(n)
    assert (float(first["ci_low"]), float(first["ci_high"])) == pytest.approx((9.45 - half, 9.45 + half), abs=1e-3)
    assert rows[-1]["trajectories"] == "50" and rows[-1]["split"] == "test_unseen" and rows[-1]["metric"] == "ADE"
    pytest.importorskip("matplotlib")
    paths, note = scaling.write(tmp_path / "s", recs, plan.seeds)
    assert note == "" and [p.name for p in paths] == ["scaling.csv", "scaling.png"]
    assert (tmp_path / "s" / "scaling.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_progress_lines_are_plain_lines(tmp_path):
    plan = _plan(tmp_path, seeds=1)
    jobs = list(plan.jobs)[:3]
    buf = io.StringIO()
    p = runner.Progress(plan, jobs, {jobs[0].job_id: 10, jobs[1].job_id: 5}, buf)
    p.show(jobs[1].job_id)
    p.job_done(jobs[1], 5, 2.0)
    p.show(jobs[2].job_id)
    lines = buf.getvalue().splitlines()
    assert "\r" not in buf.getvalue() and len(lines) == 2
    assert "0/3 jobs, 15/30 steps (50%)" in lines[0] and "(estimated)" in lines[0]
    assert lines[0].endswith("next: vint_clip-s0")
    assert "1/3 jobs, 20/30 steps (67%)" in lines[1] and "ETA 0:04" in lines[1]  # 10 steps left at 0.4 s a step


# ----------------------------------------------------------------------------- end to end


SYNTH = ["synth.train_cities=2", "synth.walks_per_city=3", "synth.test_seen_walks_per_city=1",
         "synth.test_unseen_cities=1", "synth.test_unseen_walks_per_city=2", "synth.duration_s=60",
         "synth.city_blocks=3", "synth.d_v=24", "synth.d_t=16"]
TINY = ["model.attn_dim=16", "model.num_layers=1", "model.num_heads=2", "model.decoder_dims=16,8",
        "model.baseline.dim=16", "model.baseline.layers=1", "model.baseline.heads=2",
        "model.baseline.lelan_channels=16", "model.baseline.lelan_blocks=1",
        "train.batch_size=8", "train.log_every=2", "eval.batch_size=32",
        "eval.samples_per_goal=1", "optim.lr=1e-3", "optim.warmup_steps=0"]


@pytest.mark.slow
def test_a_tiny_benchmark_writes_its_tables_and_a_rerun_trains_nothing(tmp_path, capsys):
    out = tmp_path / "bench"
    argv = ["--out", str(out), "--steps", "4", "--seeds", "2", "--only", "table1,closed_loop",
            "--variants", "urbannav,lelan", "--closed-loop-episodes", "1", f"data.root={tmp_path / 'data'}",
            *SYNTH, *TINY]
    assert runner.main(argv) == 0
    first = capsys.readouterr()
    assert "4/4 jobs, 16/16 steps (100%)" in first.err
    t1 = list(csv.DictReader(io.StringIO((out / "tables" / "table1.csv").read_text())))
    assert [r["method"] for r in t1] == ["UrbanNav", "LeLaN", "Constant velocity"]
    assert t1[0]["test_unseen_AOE_ci95"] != "" and t1[2]["test_unseen_AOE_ci95"] == ""
    assert "±" in (out / "tables" / "table1.md").read_text() and (out / "tables" / "table1.tex").is_file()
    cl = (out / "closed_loop" / "conditions_unseen.md").read_text()
    assert all(name in cl for name in ("UrbanNav", "LeLaN", "oracle"))
    tests = json.loads((out / "closed_loop" / "significance.json").read_text())
    lelan = tests["all"]["LeLaN"]  # against UrbanNav on the same episodes
    assert lelan["against"] == "UrbanNav" and lelan["shared_episodes"] == lelan["episodes"] > 0
    assert 0.0 <= lelan["mcnemar_p"] <= 1.0 and "McNemar p" in (out / "closed_loop" / "significance_all.md").read_text()
    md = (out / "benchmark.md").read_text()
    assert "## Table 1" in md and "## Closed loop" in md and "paper's ordering" in md and "CPUs" in md
    assert "UrbanNav vs LeLaN on test_unseen AOE: mean difference" in md and "paired t-test p = " in md
    assert "![Table 1](tables/table1.png)" in md and (out / "tables" / "table1.png").stat().st_size > 5000
    assert "![Closed-loop success](closed_loop/success.png)" in md and (out / "closed_loop" / "success.png").is_file()
    params = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/params.safetensors")}
    ckpts = sorted(str(p) for p in (out / "runs").glob("*/checkpoints/*"))
    assert len(params) == 4
    table = (out / "tables" / "table1.csv").read_text()

    assert runner.main(argv) == 0  # the rerun: every job finished, every closed-loop result cached
    second = capsys.readouterr()
    assert {p: p.stat().st_mtime_ns for p in params} == params
    assert sorted(str(p) for p in (out / "runs").glob("*/checkpoints/*")) == ckpts
    summary = json.loads((out / "benchmark.json").read_text())
    assert summary["invocations"][-1]["trained"] == [] and len(summary["invocations"]) == 2
    assert {r["how"] for r in summary["jobs"].values()} == {"finished before"}
    assert "driven now: none" in second.out and (out / "tables" / "table1.csv").read_text() == table


def test_a_preempted_job_stops_the_plan_and_says_a_rerun_resumes(tmp_path, monkeypatch, capsys):
    from urbannav_jax.training import experiment, loop

    plan = _plan(tmp_path, seeds=1, n=432)
    jobs = select(plan, ("table3",))
    calls = []

    def fake_train(cfg, progress=None):
        calls.append(cfg.train.name)
        if len(calls) == 2:
            return {"name": cfg.train.name, "preempted_at": 3, "steps": 10, "checkpoint": "somewhere/3"}
        return {"name": cfg.train.name, "steps": 10, "resumed_from": 0, "splits": {}}

    monkeypatch.setattr(loop, "train_and_evaluate", fake_train)
    monkeypatch.setattr(experiment, "ensure_data", lambda cfg: None)
    monkeypatch.setattr(plan_lib, "count_train_trajectories", lambda cfg: 432)
    summary = runner.run(plan, jobs, ("table3",), 0, recorded=False)
    assert summary["preempted_at"] == jobs[1].job_id and calls == [jobs[0].job_id, jobs[1].job_id]
    assert "run the same command to resume" in capsys.readouterr().out
    saved = json.loads((plan.out / runner.BENCHMARK_JSON).read_text())
    assert saved["jobs"][jobs[1].job_id]["status"] == "preempted" and saved["invocations"][-1]["stopped"] == "preempted"
    assert plan_lib.check_against_recorded(plan)  # plan.json written: the rerun continues this plan
