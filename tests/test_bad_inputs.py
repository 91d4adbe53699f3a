"""Malformed input, tried as a new user would: every case drives a public command or function
and must end in ONE line that names the file, key or field and what was expected (exit code 2
for a command), leaving every file that existed before byte-identical.

Families (``@family`` on each test): configs, stores, run dirs, checkpoints, encoder
checkpoints, splits, videos, metrics. ``URBANNAV_PROBE_LOG=verdicts.jsonl python -m pytest
tests/test_bad_inputs.py`` also writes each case's verdict (see the helpers), which is how the
same cases are counted against an older tree.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import re
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from random_store import make_dataset, make_random_store

from urbannav_jax import cli, errors, metrics
from urbannav_jax import config as config_lib
from urbannav_jax.data.store import FeatureStore

REPO = Path(__file__).resolve().parent.parent


# ----------------------------------------------------------------------------- helpers
#
# Each bad-input case ends in one of these verdicts: "clear line" (exit 2, one line; for a
# function, its error with a one-line message), "raw traceback" (another exception escaped),
# "several lines" (an error message spread over lines), "silent wrong" (it ran on: exit 0, or
# no error), "damaged" (a file that existed changed), "no such command" (an older tree), and
# "handled" for a case that needs no error (a moved run, a damaged checkpoint with an intact
# older one, an unreadable cache): it runs on correctly, with a warning where one is due.
# Every case must be a clear line; with URBANNAV_PROBE_LOG=path each verdict is also appended
# there as JSON, so the same cases can be run against an older tree to count what it did.

PROBE_LOG = os.environ.get("URBANNAV_PROBE_LOG")
DEBUG_ENV = getattr(errors, "DEBUG_ENV", "URBANNAV_DEBUG")


def family(name: str):
    """The input family a test's cases belong to (configs, stores, ...), for the probe table."""
    def mark(fn):
        fn.family = name
        return fn
    return mark


def _record(verdict: str, detail: str) -> None:
    if PROBE_LOG:
        node = os.environ.get("PYTEST_CURRENT_TEST", "?").rsplit(" ", 1)[0]
        fn = globals().get(node.split("::")[-1].split("[")[0])
        with open(PROBE_LOG, "a") as f:
            f.write(json.dumps({"case": node, "family": getattr(fn, "family", "?"), "verdict": verdict,
                                "detail": detail[-300:]}) + "\n")


def tree_digest(*roots: Path) -> dict[str, str]:
    """sha256 of every file under the roots (a run dir, a store, the inputs)."""
    out = {}
    for root in roots:
        for p in sorted(Path(root).rglob("*")):
            if p.is_file():
                out[str(p)] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def changed_files(before: dict[str, str]) -> list[str]:
    """Files that existed before and are gone or hold other bytes now (new files are fine)."""
    return [p for p, h in before.items() if not Path(p).is_file() or
            hashlib.sha256(Path(p).read_bytes()).hexdigest() != h]


def assert_unchanged(before: dict[str, str]) -> None:
    changed = changed_files(before)
    assert not changed, f"files changed or removed: {changed}"


def one_error_line(err: str, *needles: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, f"expected one line, got:\n{err}"
    line = lines[0]
    assert line.startswith("error: "), line
    assert "Traceback" not in err
    for n in needles:
        assert n in line, f"{n!r} not in {line!r}"
    return line


def run_cli(capsys, monkeypatch, argv: list[str], main=cli.main) -> tuple[int, str, str]:
    """In-process ``urbannav ...`` (or another entry point through run_command): (code, out, err)."""
    monkeypatch.delenv(DEBUG_ENV, raising=False)
    capsys.readouterr()
    try:
        main(argv)
        code = 0  # an older entry point returns on success
    except SystemExit as e:
        code = e.code or 0
    out, err = capsys.readouterr()
    return code, out, err


def run_cli_probed(capsys, monkeypatch, argv: list[str]) -> tuple[int, str, str]:
    """``run_cli`` for a case that checks its outcome itself: an escaping error is recorded first."""
    try:
        return run_cli(capsys, monkeypatch, argv)
    except Exception as e:
        _record("raw traceback", f"{type(e).__name__}: {e}")
        raise


def expect_error(capsys, monkeypatch, argv, *needles, roots=(), main=cli.main, code: int = 2) -> str:
    """Run a command on bad input: exit ``code``, one ``error:`` line holding ``needles``, no file changed."""
    before = tree_digest(*roots)
    try:
        got, _, err = run_cli(capsys, monkeypatch, argv, main)
    except AssertionError as e:  # no SystemExit at all, or the main job started (no_main_job)
        _record("damaged" if changed_files(before) else "silent wrong", str(e))
        raise
    except Exception as e:
        _record("damaged" if changed_files(before) else "raw traceback", f"{type(e).__name__}: {e}")
        raise
    lines = [line for line in err.splitlines() if line.strip()]
    if changed_files(before):
        _record("damaged", err)
    elif got == 0:
        _record("silent wrong", err)
    elif err.startswith("usage: urbannav {"):
        _record("no such command", err)
    elif len(lines) == 1 and got == code:
        _record("clear line", lines[0])
    else:
        _record("raw traceback" if "Traceback" in err else "several lines", err)
    assert got == code, err
    line = one_error_line(err, *needles)
    assert_unchanged(before)
    return line


def expect_raises(exc_type, match: str, fn, *args, roots=(), **kw) -> str:
    """Call a public function on bad input: ``exc_type`` with a one-line message matching ``match``."""
    before = tree_digest(*roots)
    try:
        fn(*args, **kw)
    except exc_type as e:
        message = str(e)
        _record("damaged" if changed_files(before) else "several lines" if "\n" in message else "clear line",
                message)
        assert "\n" not in message, message
        assert re.search(match, message), f"{match!r} not in {message!r}"
        assert_unchanged(before)
        return message
    except Exception as e:
        _record("raw traceback", f"{type(e).__name__}: {e}")
        raise
    _record("silent wrong", "no error")
    raise AssertionError(f"{fn.__name__} accepted the bad input")


@pytest.fixture
def no_main_job(monkeypatch):
    """A case that slips past the checks must fail here, not train for minutes."""
    from urbannav_jax.training import experiment

    def refuse(cfg):
        raise AssertionError("the main job started: the bad input was not caught before the work")

    monkeypatch.setattr(experiment, "run_main_job", refuse)


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("data") / "rand", n_traj=6, frames=60)


def fresh_store(tmp_path: Path, name: str = "s") -> FeatureStore:
    return make_random_store(tmp_path / name, n_traj=4, frames=40)


# ============================================================================= configs

CONFIG_OVERRIDES = [  # (override, words the one line must hold)
    ("train.steps=-5", ["override 'train.steps=-5'", "train.steps=-5", ">= 0"]),
    ("train.steps=1.5", ["train.steps", "expected int"]),
    ("train.epochs=0", ["train.epochs=0.0", "> 0"]),
    ("train.batch_size=0", ["train.batch_size=0", "> 0"]),
    ("train.log_every=0", ["train.log_every=0", "> 0"]),
    ("eval.batch_size=-1", ["eval.batch_size=-1", "> 0"]),
    ("eval.official_batch_size=0", ["eval.official_batch_size=0"]),
    ("model.attn_dim=102", ["model.attn_dim=102", "not divisible by model.num_heads=4"]),  # small.yaml: 4 heads
    ("model.image_channels=20", ["model.image_channels=20", "multiples of 16"]),
    ("model.image_widths=16,40", ["model.image_widths=[16, 40]", "multiples of 16"]),
    ("optim.authors_t_max=0", ["optim.authors_t_max=0", "positive T_max"]),
    ("model.dropout=1", ["model.dropout=1.0", "[0, 1)"]),
    ("model.decoder_dims=16,0", ["model.decoder_dims", "widths > 0"]),
    ("model.fusion=transformer", ["model.fusion", "expected 'film'"]),
    ("optim.lr=0", ["optim.lr=0.0", "> 0"]),
    ("optim.lr=.nan", ["optim.lr=nan", "finite"]),
    ("optim.weight_decay=-0.1", ["optim.weight_decay=-0.1", ">= 0"]),
    ("optim.b2=1", ["optim.b2=1.0", "[0, 1)"]),
    ("data.val_fraction=1", ["data.val_fraction=1.0", "[0, 1)"]),
    ("data.val_fraction=-0.1", ["data.val_fraction=-0.1"]),
    ("data.eval_splits=train", ["data.eval_splits=['train']", "train split"]),
    ("data.eval_splits=test_seen,test_seen", ["data.eval_splits", "named twice"]),
    ('data.eval_splits=[""]', ["data.eval_splits", "non-empty"]),
    ("data.verify=sometimes", ["data.verify", "'first_use'"]),
    ("train.controls=text_blnd", ["train.controls[0]", "'text_blind'", "'text_blnd'"]),
    ("train.controls=text_blind,text_blind", ["train.controls", "twice"]),
    ("eval.baselines=constant_velocty", ["eval.baselines[0]", "'constant_velocity'"]),
    ("sampler.search_lower=70", ["sampler.search_lower=70", "sampler.search_upper=60"]),
    ("sampler.arrived_prob=1.5", ["sampler.arrived_prob=1.5", "[0, 1]"]),
    ("model.atn_dim=3", ["unknown key 'model.atn_dim'", "did you mean 'attn_dim'"]),
    ("train.steps", ["override 'train.steps'", "expected key=value"]),
    ("=3", ["unknown key ''"]),
    ("model.attn_dim=[128", ["override 'model.attn_dim=[128'", "is not a YAML value"]),
    ("train.name={run", ["override 'train.name={run'", "is not a YAML value"]),
    ("curate.traj_clip_seconds=30.5", ["curate.traj_clip_seconds=30.5", "a whole number of seconds"]),
]


@family("configs")
@pytest.mark.parametrize("override, needles", CONFIG_OVERRIDES, ids=[c[0] for c in CONFIG_OVERRIDES])
def test_config_override_is_one_line_before_any_work(capsys, monkeypatch, tmp_path, no_main_job, override,
                                                     needles):
    monkeypatch.chdir(tmp_path)  # a run would create runs/ and data/ here: none may appear
    expect_error(capsys, monkeypatch, ["train", override], *needles)
    assert list(tmp_path.iterdir()) == []


CONFIG_FILES = [  # (file name, bytes, words)
    ("garbage.yaml", bytes(range(256)) * 4, ["garbage.yaml", "not a YAML text file"]),
    ("truncated.yaml", b"model:\n  attn_dim: [64,\n", ["truncated.yaml", "not valid YAML at line"]),
    ("tabs.yaml", b"model:\n\tattn_dim: 64\n", ["tabs.yaml", "not valid YAML"]),
    ("list.yaml", b"- model\n- train\n", ["list.yaml", "expected a mapping of sections", "got list"]),
    ("unknown.yaml", b"model:\n  attn_dimm: 64\n", ["unknown.yaml", "unknown key 'model.attn_dimm'"]),
    ("section.yaml", b"model: 3\n", ["section.yaml", "section model must be a mapping"]),
    ("wrongtype.yaml", b"model:\n  attn_dim: big\n", ["wrongtype.yaml", "model.attn_dim", "expected int"]),
    ("range.yaml", b"train:\n  steps: -5\n", ["range.yaml", "train.steps=-5"]),
    ("controls.yaml", b"train:\n  controls: [text-blind]\n", ["controls.yaml", "train.controls[0]"]),
]


@family("configs")
@pytest.mark.parametrize("name, content, needles", CONFIG_FILES, ids=[c[0] for c in CONFIG_FILES])
def test_config_file_is_one_line_naming_the_file(capsys, monkeypatch, tmp_path, no_main_job, name, content,
                                                 needles):
    path = tmp_path / name
    path.write_bytes(content)
    monkeypatch.chdir(tmp_path)
    expect_error(capsys, monkeypatch, ["train", "--config", str(path)], *needles, roots=[tmp_path])


@family("configs")
def test_config_missing_or_a_directory(capsys, monkeypatch, tmp_path, no_main_job):
    expect_error(capsys, monkeypatch, ["train", "--config", str(tmp_path / "nope.yaml")],
                 "nope.yaml", "does not exist")
    expect_error(capsys, monkeypatch, ["train", "--config", str(tmp_path)], str(tmp_path), "not a file")


@family("configs")
def test_overrides_on_both_sides_of_config(capsys, monkeypatch, tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("train:\n  steps: 9\nmodel:\n  attn_dim: 64\n")
    code, out, err = run_cli(capsys, monkeypatch, ["train", "train.batch_size=4", "--config", str(path),
                                                   "model.num_heads=4", "--help"])
    assert code == 0, err
    rows = {line.split()[0]: line.split()[1] for line in out.splitlines() if line.startswith("  ")
            and len(line.split()) >= 2}
    assert (rows["train.batch_size"], rows["model.num_heads"], rows["train.steps"], rows["model.attn_dim"]) == \
        ("4", "4", "9", "64")


@family("configs")
def test_debug_flag_and_env_show_the_traceback(capsys, monkeypatch, no_main_job):
    with pytest.raises(config_lib.ConfigError, match="train.steps=-5"):
        cli.main(["train", "train.steps=-5", "--debug"])
    monkeypatch.setenv(DEBUG_ENV, "1")
    with pytest.raises(config_lib.ConfigError):
        cli.main(["train", "train.steps=-5"])


@family("configs")
def test_train_py_and_console_script_subprocess(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop(DEBUG_ENV, None)
    proc = subprocess.run([sys.executable, str(REPO / "train.py"), "train.steps=-5"], capture_output=True,
                          text=True, cwd=tmp_path, env=env, timeout=60)
    assert proc.returncode == 2
    one_error_line(proc.stderr, "train.steps=-5")
    proc = subprocess.run([sys.executable, "-m", "urbannav_jax.cli", "train", "--debug", "optim.lr=0"],
                          capture_output=True, text=True, cwd=tmp_path, env=env, timeout=60)
    assert proc.returncode == 1 and "Traceback" in proc.stderr and "ConfigError" in proc.stderr


@family("configs")
def test_every_field_rule_rejects_a_value_with_one_line_naming_the_key():
    """Each range rule sits on its field (``knob``); each one, set from the command line to a
    value outside it, is the one-line error naming the override, the key and the range."""
    config_lib.validate(config_lib.Config())  # the defaults pass their own rules
    for name in ("small.yaml", "official.yaml"):
        config_lib.load_config(REPO / "configs" / name)
    types = {k: tp for k, _, tp in config_lib.flat_items(config_lib.Config())}
    candidates = {int: (-2, 0, 3, 200), float: (-1.0, 0.0, 1.5, 200.0), str: ("9:1",)}
    rules = config_lib.value_rules()
    assert len(rules) > 100 and {"train.steps", "model.attn_dim", "curate.vlm_hfov_deg"} <= set(rules)
    for key, rule in rules.items():
        bad = next(v for v in candidates[types[key]] if not rule.check(v))
        with pytest.raises(config_lib.ConfigError) as e:
            config_lib.load_config(overrides=[f"{key}={bad}"])
        assert str(e.value) == f"override '{key}={bad}': {key}={bad!r}: expected {rule.expected}"


@family("configs")
def test_saved_config_is_validated_by_from_dict():
    data = config_lib.to_dict(config_lib.Config())
    data["train"]["steps"] = -5
    with pytest.raises(config_lib.ConfigError, match="run.yaml: train.steps=-5"):
        config_lib.from_dict(data, "run.yaml")


@family("configs")
def test_unknown_command_is_one_line_and_help_lists_every_command(capsys, monkeypatch):
    code, _, err = run_cli(capsys, monkeypatch, ["trian"])
    assert code == 2 and err.strip() == "error: urbannav: unknown command 'trian' (see urbannav --help)"
    code, out, _ = run_cli(capsys, monkeypatch, ["--help"])
    listed = [line.split()[0] for line in out.splitlines() if line.startswith("  ")]
    assert code == 0 and sorted(listed) == sorted(cli.COMMANDS) and len(listed) == len(cli.COMMANDS)
    code, _, err = run_cli(capsys, monkeypatch, [])
    assert code == 2 and err.startswith("usage: urbannav COMMAND")


@family("configs")
@pytest.mark.parametrize("command", sorted(cli.COMMANDS))
def test_every_command_reports_a_usage_error_on_one_line(capsys, monkeypatch, command):
    """argparse would print the whole usage block first; every command says what is wrong on one
    line (a missing argument before the unknown flag where the command has required ones)."""
    line = expect_error(capsys, monkeypatch, [command, "--no-such-flag"], "--help")
    assert line.startswith(("error: urbannav ", "error: train.py")), line
    assert "--no-such-flag" in line or "required" in line, line


# ============================================================================= stores


def _train_argv(root: Path, run_dir: Path, *extra: str) -> list[str]:
    return ["train", f"data.root={root.parent}", f"data.dataset={root.name}", f"train.run_dir={run_dir}",
            "train.progress=false", "train.steps=2", "model.attn_dim=16", "model.num_layers=1",
            "model.num_heads=2", "model.decoder_dims=16,8", "train.batch_size=8", "train.controls=[]",
            "train.log_every=2", "eval.batch_size=32", "optim.lr=1e-3",  # test_training's TINY: one compile
            "eval.samples_per_goal=1", "train.eval_every=0", *extra]


def _copy_dataset(data_root: Path, tmp_path: Path) -> Path:
    import shutil

    dst = tmp_path / "data" / data_root.name
    shutil.copytree(data_root, dst, ignore=shutil.ignore_patterns(".verified.json", "eval_set-*"))
    return dst


@family("stores")
def test_train_on_a_missing_store(capsys, monkeypatch, tmp_path):
    root = tmp_path / "data" / "nowhere"
    expect_error(capsys, monkeypatch, _train_argv(root, tmp_path / "runs"), str(root / "train"),
                 "no feature store", "`urbannav extract`", "docs/real-data.md")


@family("stores")
def test_verify_missing_store(capsys, monkeypatch, tmp_path):
    expect_error(capsys, monkeypatch, ["verify", str(tmp_path / "none")], str(tmp_path / "none"),
                 "directory missing")


@family("stores")
def test_verify_directory_without_manifest(capsys, monkeypatch, tmp_path):
    (tmp_path / "s").mkdir()
    expect_error(capsys, monkeypatch, ["verify", str(tmp_path / "s")], "manifest.json", "manifest missing")


@family("stores")
def test_verify_clean_store_records_and_skips(capsys, monkeypatch, tmp_path):
    st = fresh_store(tmp_path)
    before = tree_digest(st.path)
    code, out, err = run_cli(capsys, monkeypatch, ["verify", str(st.path), "--mode", "first_use"])
    assert code == 0 and "ok (hashed 23 file(s)" in out, err
    code, out, _ = run_cli(capsys, monkeypatch, ["verify", str(st.path), "--mode", "first_use"])
    assert code == 0 and "hashed 0 file(s)" in out and "23 unchanged" in out
    assert_unchanged(before)


@family("stores")
def test_truncated_store_array(capsys, monkeypatch, tmp_path):
    st = fresh_store(tmp_path)
    f = st.path / "visual.bin"
    f.write_bytes(f.read_bytes()[:-100])
    expect_error(capsys, monkeypatch, ["verify", str(st.path)], "visual.bin", "truncated", "needs",
                 roots=[st.path])


@family("stores")
def test_missing_store_array(capsys, monkeypatch, tmp_path):
    st = fresh_store(tmp_path)
    (st.path / "poses.bin").unlink()
    expect_error(capsys, monkeypatch, ["verify", str(st.path)], "poses.bin", "'poses' is missing",
                 roots=[st.path])


@family("stores")
@pytest.mark.parametrize("edit, needles", [
    (lambda m: m.update(d_v="16"), ["manifest.json", "arrays.visual"]),
    (lambda m: m["counts"].update(frames=-1), ["manifest.json", "counts must hold non-negative ints"]),
    (lambda m: m.pop("arrays"), ["manifest.json", "field 'arrays' missing"]),
    (lambda m: m["arrays"]["poses"].update(dtype="float64"), ["manifest.json", "arrays.poses is float64",
                                                              "expected float32"]),
    (lambda m: m["arrays"]["text"].update(file="../text.bin"), ["manifest.json", "plain file name"]),
    (lambda m: m.update(schema_version=7), ["manifest.json", "schema_version 7"]),
], ids=["d_v-str", "negative-count", "no-arrays", "dtype", "file-path", "schema"])
def test_manifest_with_a_wrong_field(capsys, monkeypatch, tmp_path, edit, needles):
    st = fresh_store(tmp_path)
    m = json.loads((st.path / "manifest.json").read_text())
    edit(m)
    (st.path / "manifest.json").write_text(json.dumps(m))
    expect_error(capsys, monkeypatch, ["verify", str(st.path)], *needles, roots=[st.path])


@family("stores")
def test_manifest_not_json(capsys, monkeypatch, tmp_path):
    st = fresh_store(tmp_path)
    (st.path / "manifest.json").write_bytes(b"\x00\xffnot json")
    expect_error(capsys, monkeypatch, ["verify", str(st.path)], "manifest.json", "not valid JSON", roots=[st.path])


def _overwrite_visual_in_place(store_dir: Path) -> None:
    f = store_dir / "visual.bin"
    with open(f, "r+b") as fh:  # same size, other bytes: a copy from another extraction
        fh.seek(64)
        fh.write(np.full(32, 3.0, np.float16).tobytes())


@family("stores")
def test_store_overwritten_in_place_verify(capsys, monkeypatch, tmp_path):
    st = fresh_store(tmp_path)
    st.check_integrity("first_use")  # hashed and recorded once, clean
    _overwrite_visual_in_place(st.path)
    expect_error(capsys, monkeypatch, ["verify", str(st.path), "--mode", "first_use"], "visual.bin",
                 "SHA-256 mismatch", "overwritten in place", roots=[st.path])


@family("stores")
def test_store_overwritten_in_place_stops_training(capsys, monkeypatch, tmp_path, data_root):
    """Before: trained and printed a table. Needs the training program to call check_integrity."""
    root = _copy_dataset(data_root, tmp_path)
    _overwrite_visual_in_place(root / "train")
    expect_error(capsys, monkeypatch, _train_argv(root, tmp_path / "runs"), "visual.bin", "SHA-256 mismatch",
                 roots=[root])
    assert not (tmp_path / "runs" / "urbannav" / "params.safetensors").exists()


def _resign(store_dir: Path, name: str, row: int, value: float) -> None:
    """A non-finite value written and the manifest re-signed, as a foreign writer would."""
    m = json.loads((store_dir / "manifest.json").read_text())
    meta = m["arrays"][name]
    f = store_dir / meta["file"]
    a = np.fromfile(f, dtype=np.dtype(meta["dtype"]).newbyteorder("<")).reshape(meta["shape"])
    a[row, 0] = value
    a.tofile(f)
    meta["sha256"] = hashlib.sha256(f.read_bytes()).hexdigest()
    (store_dir / "manifest.json").write_text(json.dumps(m))


@family("stores")
def test_nan_features_are_named_at_verify(capsys, monkeypatch, tmp_path):
    st = fresh_store(tmp_path)
    _resign(st.path, "visual", 45, np.nan)
    expect_error(capsys, monkeypatch, ["verify", str(st.path)], "visual.bin", "array 'visual' row 45",
                 "trajectory 'traj_01' frame 5", "NaN or inf", roots=[st.path])


@family("stores")
def test_nan_text_features_are_named_at_verify(capsys, monkeypatch, tmp_path):
    st = fresh_store(tmp_path)
    _resign(st.path, "text", 0, np.inf)
    expect_error(capsys, monkeypatch, ["verify", str(st.path)], "text.bin", "array 'text' row 0",
                 "instruction 0", roots=[st.path])


@family("stores")
def test_inf_pose_is_named_at_verify(capsys, monkeypatch, tmp_path):
    st = fresh_store(tmp_path)
    _resign(st.path, "poses", 200 + 7, np.inf)
    expect_error(capsys, monkeypatch, ["verify", str(st.path)], "poses.bin", "trajectory 'traj_01' 5 Hz pose row 7",
                 "holds inf", roots=[st.path])


@family("stores")
def test_nan_features_stop_training_before_it_starts(capsys, monkeypatch, tmp_path, data_root):
    """Before: trained, then failed after training in the metrics ('gt holds NaN/inf')."""
    root = _copy_dataset(data_root, tmp_path)
    _resign(root / "test_unseen", "visual", 3, np.nan)
    expect_error(capsys, monkeypatch, _train_argv(root, tmp_path / "runs"), "test_unseen", "visual.bin",
                 "array 'visual' row 3", roots=[root])


@family("stores")
def test_corrupt_step_scale_at_open(capsys, monkeypatch, tmp_path):
    st = fresh_store(tmp_path)
    f = st.path / "traj_step_scale.bin"
    a = np.fromfile(f, "<f4")
    a[1] = np.nan
    a.tofile(f)
    expect_error(capsys, monkeypatch, ["verify", str(st.path)], "traj_step_scale.bin", "'traj_01'",
                 "expected a finite number", roots=[st.path])


@family("stores")
def test_unreadable_cached_eval_set_is_redrawn_with_a_warning(tmp_path):
    from urbannav_jax.data import pipeline

    st = fresh_store(tmp_path)
    cfg = config_lib.Config().sampler
    first = pipeline.ensure_eval_set(st, st.path, cfg, seed=0)
    path = pipeline.eval_set_path(st.path, cfg, 0)
    path.write_bytes(b"PK\x03\x04 truncated zip")
    try:
        with pytest.warns(UserWarning, match=f"{path.name}: not a readable evaluation set.*drawing it again"):
            again = pipeline.ensure_eval_set(st, st.path, cfg, seed=0)
    except Exception as e:
        _record("raw traceback", f"{type(e).__name__}: {e}")
        raise
    _record("handled", "redrawn with a warning")  # needs no error: the cache is redrawn
    assert np.array_equal(again.specs.traj, first.specs.traj)


# ============================================================================= run dirs, checkpoints


@family("run dirs")
def test_tables_missing_run_dir(capsys, monkeypatch, tmp_path):
    expect_error(capsys, monkeypatch, ["tables", str(tmp_path / "runs" / "gone"), "--out", str(tmp_path / "t")],
                 "runs/gone", "no such run directory")
    assert not (tmp_path / "t").exists()


@family("run dirs")
def test_tables_run_dir_without_config(capsys, monkeypatch, tmp_path):
    (tmp_path / "runs" / "a").mkdir(parents=True)
    (tmp_path / "runs" / "a" / "params.safetensors").write_bytes(b"x")
    expect_error(capsys, monkeypatch, ["tables", str(tmp_path / "runs"), "--out", str(tmp_path / "t")],
                 str(tmp_path / "runs"), "config.yaml missing", roots=[tmp_path / "runs"])


@family("run dirs")
def test_tables_unreadable_run_config(capsys, monkeypatch, tmp_path):
    run = tmp_path / "runs" / "a"
    run.mkdir(parents=True)
    (run / "config.yaml").write_text("train: {name: a\n")
    expect_error(capsys, monkeypatch, ["tables", str(run), "--out", str(tmp_path / "t")],
                 "config.yaml", "not valid YAML", roots=[run])


@family("run dirs")
def test_tables_unknown_baseline(capsys, monkeypatch, tmp_path, finished_run):
    run, _ = finished_run
    expect_error(capsys, monkeypatch, ["tables", str(run), "--out", str(tmp_path / "t"),
                                       "--baselines", "constant"], "--baselines", "'constant'", roots=[run])
    assert not (tmp_path / "t").exists()


def _run_dir_with_params(tmp_path: Path, data_root: Path, params: bytes | None) -> Path:
    run = tmp_path / "runs" / "a"
    run.mkdir(parents=True)
    cfg = config_lib.load_config(None, [f"data.root={data_root.parent}", f"data.dataset={data_root.name}",
                                        "train.name=a", f"train.run_dir={tmp_path / 'runs'}"])
    (run / "config.yaml").write_text(config_lib.dump_yaml(cfg))
    if params is not None:
        (run / "params.safetensors").write_bytes(params)
    return run


def _run_with(tmp_path: Path, name: str, *overrides: str) -> Path:
    run = tmp_path / "runs" / name
    run.mkdir(parents=True)
    cfg = config_lib.load_config(None, [f"train.name={name}", *overrides])
    (run / "config.yaml").write_text(config_lib.dump_yaml(cfg))
    return run


@family("tables")
@pytest.mark.parametrize("override, needle", [
    ("sampler.pred=5", "sampler.pred=5 but"),
    ("sampler.context=6", "sampler.context=6 but"),
    ("data.eval_seed=3", "data.eval_seed=3 but"),
    ("eval.samples_per_goal=2", "eval.samples_per_goal=2 but"),
    ("data.dataset=other", "data.dataset='other' but"),
], ids=["horizon", "context", "eval-seed", "samples-per-goal", "dataset"])
def test_tables_refuse_runs_scored_on_different_samples(capsys, monkeypatch, tmp_path, override, needle):
    a, b = _run_with(tmp_path, "a"), _run_with(tmp_path, "b", override)
    line = expect_error(capsys, monkeypatch, ["tables", str(a), str(b), "--out", str(tmp_path / "t")],
                        str(b), needle, "same samples", roots=[a, b])
    assert str(a) in line
    assert not (tmp_path / "t").exists()


@family("tables")
def test_tables_samples_per_goal_given_for_all_runs_makes_them_comparable(tmp_path):
    from urbannav_jax import cli as cli_mod

    a, b = _run_with(tmp_path, "a"), _run_with(tmp_path, "b", "eval.samples_per_goal=2", "optim.lr=0.5")
    cli_mod.check_comparable([a, b], samples_per_goal=4)  # the flag sets it for every run; lr is the model's own
    with pytest.raises(cli_mod.RunDirError, match="eval.samples_per_goal=2"):
        cli_mod.check_comparable([a, b])


def _real_params_bytes(tmp_path: Path) -> bytes:
    from safetensors.numpy import save_file

    f = tmp_path / "p.safetensors"
    save_file({"params/w": np.ones((64, 64), np.float32)}, str(f))
    return f.read_bytes()


@family("checkpoints")
@pytest.mark.parametrize("kind", ["truncated", "garbage", "empty"])
def test_tables_damaged_params(capsys, monkeypatch, tmp_path, data_root, kind):
    good = _real_params_bytes(tmp_path)
    params = {"truncated": good[: len(good) // 2], "garbage": b"\x89garbage" * 50, "empty": b""}[kind]
    run = _run_dir_with_params(tmp_path, data_root, params)
    line = expect_error(capsys, monkeypatch, ["tables", str(run), "--out", str(tmp_path / "t")],
                        str(run / "params.safetensors"), "not a readable safetensors file", roots=[run])
    assert "Error while deserializing" in line or "header" in line  # the cause, after the file


@family("checkpoints")
def test_tables_run_without_params(capsys, monkeypatch, tmp_path, data_root):
    run = _run_dir_with_params(tmp_path, data_root, None)
    expect_error(capsys, monkeypatch, ["tables", str(run), "--out", str(tmp_path / "t")],
                 "params.safetensors", "did the run finish", roots=[run])


# ============================================================================= encoder checkpoints


@pytest.fixture
def tiny_dinov2(tmp_path):
    from tiny_checkpoints import write_tiny_dinov2

    return write_tiny_dinov2(tmp_path / "dinov2")


@family("encoder checkpoints")
@pytest.mark.parametrize("damage, needles", [
    (lambda d: (d / "model.safetensors").write_bytes(b"garbage" * 100),
     ["model.safetensors", "not a readable safetensors"]),
    (lambda d: (d / "model.safetensors").write_bytes((d / "model.safetensors").read_bytes()[:5000]),
     ["model.safetensors", "not a readable safetensors"]),
    (lambda d: (d / "config.json").write_bytes(b"\xff\xfe{"), ["config.json", "not valid JSON"]),
    (lambda d: (d / "config.json").write_text('{"model_type": "bert"}'), ["config.json", "model_type is 'bert'"]),
    (lambda d: (d / "model.safetensors").unlink(), ["no model.safetensors"]),
], ids=["garbage", "truncated", "config-bytes", "model-type", "no-weights"])
def test_damaged_vision_checkpoint(tiny_dinov2, damage, needles):
    from urbannav_jax.encoders import CheckpointError, load_vision_encoder

    damage(tiny_dinov2)
    expect_raises(CheckpointError, ".*".join(map(re.escape, needles)), load_vision_encoder, tiny_dinov2,
                  roots=[tiny_dinov2])
    assert issubclass(CheckpointError, errors.UserError)


@family("encoder checkpoints")
def test_garbage_text_checkpoint(tmp_path):
    from tiny_checkpoints import write_tiny_clip_text

    from urbannav_jax.encoders import CheckpointError, load_text_encoder

    text = write_tiny_clip_text(tmp_path / "clip")
    (text / "model.safetensors").write_bytes(b"not safetensors at all" * 20)
    expect_raises(CheckpointError, "model.safetensors: not a readable safetensors file", load_text_encoder, text,
                  roots=[text])


@family("encoder checkpoints")
def test_garbage_vision_checkpoint_through_extract(capsys, monkeypatch, tmp_path):
    from official_fixtures import make_official_dataset
    from tiny_checkpoints import write_tiny_clip_text, write_tiny_dinov2

    fx = make_official_dataset(tmp_path / "official", n_traj=2, n_frames=12)
    text = write_tiny_clip_text(tmp_path / "clip")
    vision = write_tiny_dinov2(tmp_path / "dinov2")
    (vision / "model.safetensors").write_bytes(b"not safetensors at all" * 20)
    expect_error(capsys, monkeypatch, ["extract", "--data", str(fx.data_dir), "--split",
                                       f"train={fx.split_files['train']}", "--text-encoder", str(text),
                                       "--vision-encoder", str(vision), "--out", str(tmp_path / "out"),
                                       "--no-progress", "--workers", "1"],
                 str(vision / "model.safetensors"), "not a readable safetensors file",
                 roots=[tmp_path / "official", text, vision])


# ============================================================================= split files


def _run_command(main, argv):
    """What ``python -m urbannav_jax.<module>`` does with a module's main."""
    run = getattr(errors, "run_command", None)
    if run is None:  # an older tree: the module's own handling only
        sys.exit(main(argv))
    run(main, argv)


def _validate(argv):
    from urbannav_jax.official import validate

    return _run_command(validate.main, argv)


@pytest.fixture(scope="module")
def official(tmp_path_factory):
    from official_fixtures import make_official_dataset

    return make_official_dataset(tmp_path_factory.mktemp("official"), n_traj=2, n_frames=12)


@family("splits")
@pytest.mark.parametrize("content, needles", [
    (pickle.dumps({"train": ["a"]}, protocol=4), ["the pickle holds dict, expected a list of str"]),
    (pickle.dumps([1, 2], protocol=4), ["item 0 is int, expected str"]),
    (pickle.dumps(["../etc"], protocol=4), ["item 0", "not a valid trajectory id"]),
    (b"\x80\x04\x95garbage", ["not a loadable pickle"]),
    (b"cos\nsystem\n(S'echo hi'\ntR.", ["refusing global os.system"]),
    (b"", ["empty file"]),
], ids=["dict", "ints", "path-id", "garbage", "global", "empty"])
def test_bad_split_file(capsys, monkeypatch, tmp_path, official, content, needles):
    split = tmp_path / "split.pkl"
    split.write_bytes(content)
    expect_error(capsys, monkeypatch, [str(official.data_dir), "--split", str(split)], str(split), *needles,
                 roots=[tmp_path, official.root], main=_validate)


@family("splits")
def test_missing_split_file_and_data_dir_subprocess(tmp_path, official):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop(DEBUG_ENV, None)
    for argv, needle in (([str(official.data_dir), "--split", str(tmp_path / "none.pkl")], "none.pkl"),
                         ([str(tmp_path / "nodata")], "nodata")):
        proc = subprocess.run([sys.executable, "-m", "urbannav_jax.official.validate", *argv],
                              capture_output=True, text=True, env=env, timeout=60)
        assert proc.returncode == 2, proc.stderr
        one_error_line(proc.stderr, needle)


# ============================================================================= videos


@family("videos")
@pytest.mark.parametrize("content", [b"", b"\x00\x00\x00\x18ftypmp42 garbage" * 10], ids=["empty", "garbage"])
def test_unreadable_video(capsys, monkeypatch, tmp_path, content):
    from urbannav_jax.official import video

    path = tmp_path / "walk.mp4"
    path.write_bytes(content)
    # Every video is opened before the first is split: one line, exit 2, no clip folder.
    expect_error(capsys, monkeypatch, [str(path), "--out", str(tmp_path / "clips")], "walk.mp4",
                 main=lambda a: _run_command(video.main, a), code=2, roots=[tmp_path])
    assert not (tmp_path / "clips").exists()


@family("videos")
def test_missing_video(capsys, monkeypatch, tmp_path):
    from urbannav_jax.official import video

    expect_error(capsys, monkeypatch, [str(tmp_path / "none.mp4"), "--out", str(tmp_path / "clips")], "none.mp4",
                 main=lambda a: _run_command(video.main, a), code=2)
    assert not (tmp_path / "clips").exists()


# ============================================================================= metrics

GT = np.tile(np.array([[1.0, 0.0], [2.0, 0.0]]), (4, 1, 1))


def _metrics_error(match: str, *args, **kw) -> str:
    return expect_raises(ValueError, match, metrics.trajectory_metrics, *args, **kw)


@family("metrics")
def test_metrics_nan_predictions_name_the_rows():
    pred = GT.copy()
    pred[[1, 3], 0, 1] = np.nan
    _metrics_error(r"NaN/inf in 2 of 4 sample\(s\) \(first rows \[1, 3\]\).*nonfinite='drop'", pred, GT)
    m = metrics.trajectory_metrics(pred, GT, nonfinite="drop")
    assert m["nonfinite_dropped"] == 2.0 and m["ADE"] == 0.0


@family("metrics")
def test_metrics_inf_prediction():
    pred = GT.copy()
    pred[0, 1, 0] = np.inf
    _metrics_error(r"NaN/inf in 1 of 4", pred, GT)


@family("metrics")
def test_metrics_nan_logit_never_correct():
    logits, labels = np.array([np.nan, np.nan, -1.0, 1.0]), np.array([0, 0, 0, 1])
    _metrics_error("NaN/inf in 2 of 4", GT, GT, logits, labels)
    m = metrics.trajectory_metrics(GT, GT, logits, labels, mode="official", batch_size=4)
    assert m["arrival_acc"] == 0.5  # torch would count a NaN logit against label 0 as right


@family("metrics")
def test_metrics_official_counts_dropped_nan_batches():
    pred = GT.copy()
    pred[0, 0, 0] = np.nan
    m = metrics.trajectory_metrics(pred, GT, mode="official", batch_size=2)
    assert m["nan_batches_dropped"] == 1.0 and np.isfinite(m["AOE"])


@family("metrics")
@pytest.mark.parametrize("which", ["pred", "gt", "weights"])
def test_metrics_complex_refused(which):
    args = {"pred": GT.copy(), "gt": GT.copy(), "weights": np.ones(4)}
    args[which] = args[which] + 0j
    _metrics_error(f"{which} has dtype complex128, expected (a )?real", args["pred"], args["gt"],
                   weights=args["weights"])


@family("metrics")
@pytest.mark.parametrize("pred, gt, match", [
    (GT[:, :, :1], GT, r"pred has shape \(4, 2, 1\), expected \(N, H, 2\)"),
    (GT[:3], GT, r"pred shape \(3, 2, 2\) != gt shape \(4, 2, 2\)"),
    (GT[0], GT[0], r"pred has shape \(2, 2\), expected \(N, H, 2\)"),
    (GT.astype(str), GT, "pred has dtype <U32, expected a real number type"),
], ids=["last-dim", "rows", "ndim", "strings"])
def test_metrics_shape_errors(pred, gt, match):
    _metrics_error(match, pred, gt)


@family("metrics")
def test_metrics_bad_options():
    _metrics_error("nonfinite='ignore', expected 'raise' or 'drop'", GT, GT, nonfinite="ignore")
    _metrics_error("mode='fast'", GT, GT, mode="fast")
    _metrics_error("batch_size >= 1", GT, GT, mode="official")
    _metrics_error(r"arrival_logits has shape \(3,\), expected \(4,\)", GT, GT, np.zeros(3), np.zeros(4))
    _metrics_error("gt holds NaN/inf in 1 sample", GT, np.where(np.arange(4)[:, None, None] == 2, np.nan, GT))


# ============================================================================= finished runs: nothing is lost


def _train(argv: list[str]) -> int:
    try:
        cli.main(argv)
    except SystemExit as e:
        return e.code or 0
    return 0


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory, data_root) -> tuple[Path, list[str]]:
    """One finished tiny run, trained through the command line; (run dir, its argv)."""
    runs = tmp_path_factory.mktemp("runs")
    argv = _train_argv(data_root, runs, "train.name=done")
    assert _train(argv) == 0
    run = runs / "done"
    assert (run / "params.safetensors").is_file() and (run / "results.json").is_file()
    return run, argv


@family("run dirs")
def test_changed_config_on_a_finished_run_is_refused_before_writing(capsys, monkeypatch, finished_run):
    """Before: config.yaml was rewritten first, then the resume check refused: the run was damaged."""
    run, argv = finished_run
    expect_error(capsys, monkeypatch, [*argv, "optim.lr=0.5"], "config.yaml", "optim.lr", roots=[run])


@family("run dirs")
def test_changed_model_on_a_finished_run_is_refused(capsys, monkeypatch, finished_run):
    run, argv = finished_run
    expect_error(capsys, monkeypatch, [*argv, "model.num_layers=2"], "model.num_layers", roots=[run])


def _run_files(run: Path) -> dict[str, str]:
    """A run directory's files but main_job.json, the record of the latest job (its wall time)."""
    return {p: h for p, h in tree_digest(run).items() if not p.endswith("main_job.json")}


def test_rerun_of_a_finished_run_changes_nothing(capsys, monkeypatch, finished_run):
    run, argv = finished_run
    before = _run_files(run)
    code, out, err = run_cli(capsys, monkeypatch, argv)
    assert code == 0, err
    assert "already finished" in out
    assert_unchanged(before)


@family("run dirs")
def test_moved_run_directory_is_still_the_same_run(capsys, monkeypatch, tmp_path, finished_run):
    """Before: a run dir moved elsewhere (train.run_dir changed) was refused or retrained."""
    import shutil

    run, argv = finished_run
    moved = tmp_path / "elsewhere" / run.name
    shutil.copytree(run, moved)
    before = _run_files(moved)
    new_argv = [a for a in argv if not a.startswith("train.run_dir=")] + [f"train.run_dir={moved.parent}"]
    code, out, err = run_cli_probed(capsys, monkeypatch, new_argv)
    _record("handled" if code == 0 and not changed_files(before) else
            "damaged" if changed_files(before) else "raw traceback", err)
    assert code == 0, err
    assert "already finished" in out
    assert_unchanged(before)


@pytest.mark.slow
@family("checkpoints")
def test_stop_after_then_a_damaged_checkpoint_falls_back(capsys, monkeypatch, tmp_path, data_root):
    """The main job stops at train.stop_after with a checkpoint; a damaged newest checkpoint is
    set aside (kept, byte-identical) and the run resumes from the previous one."""
    runs = tmp_path / "runs"
    argv = _train_argv(data_root, runs, "train.name=s", "train.steps=4", "train.checkpoint_every=1")
    code, out, err = run_cli_probed(capsys, monkeypatch, [*argv, "train.stop_after=2"])
    if "stopped at step 2" not in out:
        _record("silent wrong", out[-300:])
    assert code == 0, err
    run = runs / "s"
    assert "stopped at step 2" in out and not (run / "params.safetensors").exists()
    steps = sorted(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit())
    assert steps[-1] == 2 and 1 in steps, steps
    newest = max((p for p in (run / "checkpoints" / "2").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    newest.write_bytes(newest.read_bytes()[: newest.stat().st_size // 2])
    damaged = tree_digest(run / "checkpoints" / "2")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        code, out, err = run_cli_probed(capsys, monkeypatch, argv)
    text = err + "".join(str(w.message) for w in caught)
    _record("handled" if code == 0 and "checkpoint step 2" in text else "raw traceback", text[-300:])
    assert code == 0, err
    assert "checkpoint step 2" in text and (run / "params.safetensors").is_file()
    kept = {p.replace(str(run / "checkpoints" / "2"), ""): h for p, h in damaged.items()}
    aside = next((run / "checkpoints-damaged").iterdir())
    assert {p.replace(str(aside), ""): h for p, h in tree_digest(aside).items()} == kept
