"""Export (urbannav_jax.export): run directory -> policy bundle (docs/REFERENCE.md, "Deployment").

What each variant takes as inputs, the manifest and its checksums, the example batch against the
training-side apply, the atomic write and its refusals, other platforms' lowerings, bfloat16."""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from safetensors import safe_open

sys.path.insert(0, str(Path(__file__).parent))
from export_runs import HAVE_JAX2ONNX, make_run_dir, needs_jax2onnx  # noqa: E402

import urbannav_jax  # noqa: E402
from urbannav_jax import config as config_lib  # noqa: E402
from urbannav_jax import runtime  # noqa: E402
from urbannav_jax.export import ExportError, bundle_writer, export_bundle, main  # noqa: E402
from urbannav_jax.export.features import describe_features  # noqa: E402
from urbannav_jax.export.inference import infer_dims, input_specs, output_specs  # noqa: E402
from urbannav_jax.models import policy  # noqa: E402
from urbannav_jax.run_files import RunDir  # noqa: E402
from urbannav_jax.runtime import bundle  # noqa: E402


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    run = make_run_dir(root / "run", fusion="film", pose_token=True, fusion_norm="batch")
    return run, export_bundle(run.path, root / "bundle", onnx=HAVE_JAX2ONNX)


def forward(variables, obs, text, past, model_cfg):
    """The training-side forward, jitted (eager Flax runs op by op: seconds per call here)."""
    return jax.jit(lambda v, o, t, p: policy.forward(v, o, t, p, model_cfg, train=False))(variables, obs, text, past)


def _names(specs) -> list[str]:
    return [s.name for s in specs]


@pytest.mark.parametrize("fusion, model, expected", [
    ("film", {}, ["obs_features", "text_feature", "step_length_m"]),
    ("film", {"pose_token": True}, ["obs_features", "text_feature", "past_poses", "step_length_m"]),
    ("mlp", {}, ["obs_features", "text_feature", "past_poses", "step_length_m"]),
    ("cross_attention", {}, ["obs_features", "text_feature", "step_length_m"]),
    ("film_image", {}, ["obs_features", "text_feature", "image", "step_length_m"]),
])
def test_inputs_are_the_fields_the_variant_reads(tmp_path, fusion, model, expected):
    run = make_run_dir(tmp_path / "run", fusion=fusion, d_v=20, d_t=12, **model)
    cfg = run.config
    dims = infer_dims(run.load_variables()["params"], cfg)
    assert (dims.d_v, dims.d_t, dims.context, dims.pred) == (20, 12, 8, 8)
    specs = input_specs(cfg, dims)
    assert _names(specs) == expected
    if fusion == "film_image":
        assert specs[2].shape == ("B", 16, 16, 3) and specs[2].dtype == "uint8"
    assert _names(output_specs(dims)) == ["waypoints", "waypoints_m", "headings", "arrival_prob"]


def test_manifest_describes_the_bundle(exported):
    run, result = exported
    m = json.loads((result.out_dir / bundle.MANIFEST_FILE).read_text())
    assert m["format"] == bundle.BUNDLE_FORMAT and m["schema_version"] == bundle.SCHEMA_VERSION
    assert m["project_version"] == urbannav_jax.__version__
    assert config_lib.from_dict(m["config"]) == run.config  # the resolved config, round-trips
    assert m["inputs"][0] == {"name": "obs_features", "shape": ["B", 8, 24], "dtype": "float32", "unit": "feature",
                              "description": m["inputs"][0]["description"]}
    assert {o["name"]: o["unit"] for o in m["outputs"]} == {
        "waypoints": "step", "waypoints_m": "m", "headings": "rad", "arrival_prob": "probability"}
    assert m["policy"]["jax"]["params"] == "arguments" and m["policy"]["jax"]["platforms"] == ["cpu"]
    onnx = {bundle.ONNX_FILE} if HAVE_JAX2ONNX else set()
    assert set(m["files"]) == {bundle.PARAMS_FILE, bundle.JAX_FILE, bundle.EXAMPLE_FILE} | onnx
    for rel, digest in m["files"].items():
        assert bundle.sha256_file(result.out_dir / rel) == digest
    assert m["features"]["kind"] == "unknown"  # the run's store is not on disk here
    assert not [p for p in result.out_dir.parent.iterdir() if p.name.startswith(".")]  # no temp dirs left


def test_params_are_the_runs_with_flat_keys(exported):
    run, result = exported
    with safe_open(str(result.out_dir / bundle.PARAMS_FILE), framework="np") as f:
        keys = set(f.keys())
        kernel = f.get_tensor("params/waypoint_head/kernel")
    assert any(k.startswith("batch_stats/") for k in keys)
    want = run.load_variables()["params"]["waypoint_head"]["kernel"]
    np.testing.assert_array_equal(kernel, want)


def test_example_outputs_are_the_training_side_apply(exported):
    run, result = exported
    with np.load(result.out_dir / bundle.EXAMPLE_FILE) as z:
        obs, text, past = z["inputs/obs_features"], z["inputs/text_feature"], z["inputs/past_poses"]
        step, waypoints, prob = z["inputs/step_length_m"], z["outputs/waypoints"], z["outputs/arrival_prob"]
        headings, waypoints_m = z["outputs/headings"], z["outputs/waypoints_m"]
    out = forward(run.load_variables(), obs, text, past, run.config.model)
    np.testing.assert_allclose(waypoints, out.waypoints, atol=1e-6)
    np.testing.assert_allclose(waypoints_m, np.asarray(out.waypoints) * step[:, None, None], atol=1e-6)
    np.testing.assert_allclose(prob, jax.nn.sigmoid(out.arrival_logit), atol=1e-6)
    o = np.asarray(out.orientation)
    np.testing.assert_allclose(headings, np.arctan2(o[..., 0], o[..., 1]), atol=1e-6)
    diffs = result.manifest["example"]["max_abs_diff_at_export"]
    assert diffs["jax"] <= 1e-5 and diffs.get("onnx", 0.0) <= 1e-4
    assert ("onnx" in diffs) == HAVE_JAX2ONNX


def test_serialized_function_serves_new_params(exported, tmp_path):
    """Params are arguments: the same policy.jaxexport runs another run's params of the same config."""
    from jax import export
    from safetensors.numpy import load_file

    from urbannav_jax.run_files import flatten_variables

    run, result = exported
    other = make_run_dir(tmp_path / "other", fusion="film", pose_token=True, seed=7)
    exp = export.deserialize(bytearray((result.out_dir / bundle.JAX_FILE).read_bytes()))
    with np.load(result.out_dir / bundle.EXAMPLE_FILE) as z:
        ins = [z["inputs/" + s["name"]] for s in result.manifest["inputs"]]
    mine = exp.call(load_file(str(result.out_dir / bundle.PARAMS_FILE)), *ins)
    theirs = exp.call(flatten_variables(other.load_variables()), *ins)
    out = forward(other.load_variables(), *ins[:3], other.config.model)
    np.testing.assert_allclose(theirs[0], out.waypoints, atol=1e-5)
    assert not np.allclose(mine[0], theirs[0])


def test_refuses_to_replace_a_non_bundle_dir(exported, tmp_path):
    run, _ = exported
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "keep.txt").write_text("mine")
    with pytest.raises(ExportError, match="not a policy bundle; refusing to replace it"):
        export_bundle(run.path, tmp_path / "notes", onnx=False)
    assert (tmp_path / "notes" / "keep.txt").read_text() == "mine"
    (tmp_path / "file").write_text("x")
    with pytest.raises(ExportError, match="file: is a file; expected an output directory"):
        export_bundle(run.path, tmp_path / "file", onnx=False)


@pytest.mark.parametrize("kwargs, message", [
    ({"platforms": ("cpu", "gpu")}, "--platforms: expected some of cpu, cuda, rocm, tpu, got cpu, gpu"),
    ({"precision": "float16"}, "--precision: expected one of float32, bfloat16, got 'float16'"),
    ({"precision": "bfloat16", "onnx": True}, "--precision bfloat16: ONNX Runtime's CPU kernels take no bfloat16"),
])
def test_rejects_bad_options_before_work(exported, tmp_path, kwargs, message):
    run, _ = exported
    with pytest.raises(ExportError, match=message):
        export_bundle(run.path, tmp_path / "b", **{"onnx": False, **kwargs})
    assert not (tmp_path / "b").exists()


def test_rejects_unfinished_run(tmp_path):
    make_run_dir(tmp_path / "run")
    (tmp_path / "run" / "params.safetensors").unlink()
    with pytest.raises(ExportError, match="params.safetensors: missing; export needs a finished run"):
        export_bundle(tmp_path / "run", tmp_path / "b")
    with pytest.raises(ExportError, match="not a directory"):
        export_bundle(tmp_path / "nowhere", tmp_path / "b")


@pytest.mark.parametrize("edit, needle", [
    ("model.attn_dim=16", r"params \S+: the run holds \(\d+,( \d+)?\), its config.yaml.s model needs \("),
    ("model.num_layers=2", "the run holds nothing, its config.yaml's model needs"),
    ("model.hallucination=false", "the run holds .*, its config.yaml's model needs nothing"),
], ids=["width", "layers", "head"])
def test_a_config_edited_after_training_is_named_before_any_work(exported, tmp_path, edit, needle):
    run, _ = exported
    copy = Path(shutil.copytree(run.path, tmp_path / "run"))
    cfg = config_lib.load_config(copy / "config.yaml", [edit])
    (copy / "config.yaml").write_text(config_lib.dump_yaml(cfg))
    with pytest.raises(bundle.BundleError, match=needle) as e:
        export_bundle(copy, tmp_path / "b", onnx=False)
    assert "\n" not in str(e.value) and "belong together" in str(e.value) and not (tmp_path / "b").exists()


def _fake_export(monkeypatch):
    """Skip the compile: a fake serialized function whose self-check sees the expected outputs;
    the write path runs as it is."""
    seen = {}
    real = bundle_writer.reference_outputs

    def reference(*a, **k):
        seen["out"] = real(*a, **k)
        return seen["out"]

    monkeypatch.setattr(bundle_writer, "reference_outputs", reference)
    monkeypatch.setattr(bundle_writer, "export_jax", lambda *a, **k: b"fake")
    monkeypatch.setattr(bundle_writer, "_run_serialized", lambda *a: seen["out"])


def test_failed_export_leaves_nothing_and_old_bundle_intact(exported, tmp_path, monkeypatch):
    run, result = exported
    _fake_export(monkeypatch)
    out = tmp_path / "bundle"
    export_bundle(run.path, out, onnx=False)
    before = json.loads((out / bundle.MANIFEST_FILE).read_text())["files"]

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(bundle_writer.np, "savez", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        export_bundle(run.path, out, onnx=False)
    assert json.loads((out / bundle.MANIFEST_FILE).read_text())["files"] == before
    with pytest.raises(RuntimeError, match="disk full"):
        export_bundle(run.path, tmp_path / "fresh", onnx=False)
    assert sorted(os.listdir(tmp_path)) == ["bundle"]  # no half bundle, no temp dir


def test_replaces_an_existing_bundle(exported, tmp_path, monkeypatch):
    run, _ = exported
    _fake_export(monkeypatch)
    out = tmp_path / "bundle"
    export_bundle(run.path, out, onnx=False)
    (out / "stale.txt").write_text("from before")
    export_bundle(run.path, out, onnx=False)
    assert not (out / "stale.txt").exists() and (out / bundle.MANIFEST_FILE).is_file()
    assert sorted(os.listdir(tmp_path)) == ["bundle"]


def test_cli_lowers_for_other_platforms(exported, tmp_path, capsys):
    """cuda and tpu lower without their hardware; the CPU part still runs here."""
    run, _ = exported
    assert main([str(run.path), str(tmp_path / "b"), "--platforms", "cpu,cuda,tpu", "--no-onnx"]) == 0
    assert "jax: max |output - training apply|" in capsys.readouterr().out
    from jax import export

    exp = export.deserialize(bytearray((tmp_path / "b" / bundle.JAX_FILE).read_bytes()))
    assert tuple(exp.platforms) == ("cpu", "cuda", "tpu")
    policy_ = runtime.load(tmp_path / "b")
    assert policy_.spec.input("past_poses").shape == ("B", 8, 2)


def test_synthetic_features_say_they_come_from_elsewhere(tmp_path):
    split = tmp_path / "data" / "urbannav_synth" / "train"
    split.mkdir(parents=True)
    np.array([0.5, 0.7, 0.9], np.float32).tofile(split / "traj_step_scale.bin")
    (split / "manifest.json").write_text(json.dumps({
        "encoders": {"visual": "synth-scene-projection-v1", "text": "synth-text-projection-v1"},
        "arrays": {"traj_step_scale": {"file": "traj_step_scale.bin", "dtype": "float32", "shape": [3]}}}))
    run = make_run_dir(tmp_path / "run", data_root=tmp_path / "data", dataset="urbannav_synth")
    source = describe_features(run.config)
    assert source.kind == "synthetic" and "features come from elsewhere" in source.note
    assert source.typical_step_length_m == pytest.approx(0.7)


@pytest.mark.slow
@pytest.mark.parametrize("fusion, model", [
    ("mlp", {"fusion_norm": "layer"}),
    ("cross_attention", {"pose_token": True}),
    ("film", {"orientation_head": False, "hallucination": False}),
    ("film_image", {}),
    ("film", {"text_blind": True}),
])
@needs_jax2onnx
def test_every_variant_exports_and_both_backends_match(tmp_path, fusion, model):
    run = make_run_dir(tmp_path / "run", fusion=fusion, **model)
    result = export_bundle(run.path, tmp_path / "b", onnx=True)
    with np.load(result.out_dir / bundle.EXAMPLE_FILE) as z:
        ins = {k[7:]: z[k] for k in z.files if k.startswith("inputs/")}
        want = {k[8:]: z[k] for k in z.files if k.startswith("outputs/")}
    for backend, atol in (("jax", 1e-5), ("onnx", 1e-4)):
        got = runtime.load(result.out_dir, backend=backend)(**ins)
        for k in want:
            np.testing.assert_allclose(got[k], want[k], atol=atol, err_msg=f"{backend} {k}")


@pytest.mark.slow
def test_bfloat16_export(tmp_path):
    run = make_run_dir(tmp_path / "run", fusion="film", pose_token=True)
    result = export_bundle(run.path, tmp_path / "b", onnx=False, precision="bfloat16")
    assert result.manifest["precision"] == "bfloat16" and result.manifest["config"]["model"]["dtype"] == "bfloat16"
    with safe_open(str(result.out_dir / bundle.PARAMS_FILE), framework="np") as f:
        assert str(f.get_tensor("params/waypoint_head/kernel").dtype) == "bfloat16"
    p = runtime.load(result.out_dir)
    with np.load(result.out_dir / bundle.EXAMPLE_FILE) as z:
        ins = {k[7:]: z[k] for k in z.files if k.startswith("inputs/")}
    f32 = forward(RunDir(run.path).load_variables(), ins["obs_features"], ins["text_feature"], ins["past_poses"],
                  run.config.model)
    np.testing.assert_allclose(p(**ins)["waypoints"], f32.waypoints, atol=0.1)


def _extracted_store(tmp_path: Path, vision_dir: Path, text_dir: Path, vision_name: str, text_name: str) -> Path:
    """A training-store manifest as urbannav_jax.extract writes it (only the fields export reads)."""
    from urbannav_jax.extract.runner import directory_sha256

    split = tmp_path / "data" / "real" / "train"
    split.mkdir(parents=True)
    (split / "manifest.json").write_text(json.dumps({
        "encoders": {"visual": vision_name, "text": text_name},
        "source": {"extraction": {
            "vision_encoder": {"path": str(vision_dir), "name": vision_name, "sha256": directory_sha256(vision_dir)},
            "text_encoder": {"path": str(text_dir), "name": text_name, "sha256": directory_sha256(text_dir)},
            "preprocess": {"resize": [56, 84], "crop": [56, 70], "mean": [0.485, 0.456, 0.406],
                           "std": [0.229, 0.224, 0.225]},
            "pool_grid": None, "dtype": "float32"}}}))
    return tmp_path / "data"


def test_real_encoders_are_exported_beside_the_policy(tmp_path):
    from tiny_checkpoints import write_tiny_clip_text, write_tiny_dinov2

    from urbannav_jax.encoders import ImagePreprocess, load_text_encoder, load_vision_encoder

    vision_dir, text_dir = write_tiny_dinov2(tmp_path / "dino"), write_tiny_clip_text(tmp_path / "clip")
    vision = load_vision_encoder(vision_dir, preprocess=ImagePreprocess(resize=(56, 84), crop=(56, 70)))
    text = load_text_encoder(text_dir)
    root = _extracted_store(tmp_path, vision_dir, text_dir, vision.name, text.name)
    run = make_run_dir(tmp_path / "run", d_v=vision.dim, d_t=text.dim, data_root=root, dataset="real")
    result = export_bundle(run.path, tmp_path / "b", onnx=False)
    m = result.manifest
    assert m["features"]["kind"] == "extracted" and set(m["encoders"]) == {"vision", "text"}
    assert m["encoders"]["text"]["tokenizer"]["files"] == ["tokenizer.json", "tokenizer_config.json"]
    assert "tokenizer/tokenizer.json" in m["files"]
    loaded = runtime.load(result.out_dir)
    frames = np.random.default_rng(3).integers(0, 256, (3, 56, 84, 3), dtype=np.uint8)
    np.testing.assert_allclose(loaded.encode_image(frames), vision.encode(frames), atol=1e-5)
    ids = text.tokenize(["walk to the red door", "left", "the"])
    np.testing.assert_allclose(loaded.encode_text(ids), text.encode_ids(ids), atol=1e-5)
    with pytest.raises(runtime.BundleError, match=r"expected \(B, 56, 84, 3\) .* or \(B, 56, 70, 3\)"):
        loaded.encode_image(frames[:, :50])
    with pytest.raises(runtime.BundleError, match="expected a int32 NumPy array, got int64"):
        loaded.encode_text(ids.astype(np.int64))


def test_encoder_that_did_not_make_the_features_is_refused(tmp_path):
    from tiny_checkpoints import write_tiny_clip_text, write_tiny_dinov2

    vision_dir, text_dir = write_tiny_dinov2(tmp_path / "dino"), write_tiny_clip_text(tmp_path / "clip")
    other = write_tiny_dinov2(tmp_path / "dino2", seed=5)
    root = _extracted_store(tmp_path, vision_dir, text_dir, "dino/dinov2-cls@r56x84-c56x70", "clip/clip-text")
    run = make_run_dir(tmp_path / "run", d_v=32, d_t=16, data_root=root, dataset="real")
    with pytest.raises(runtime.BundleError, match="is 'dino2/dinov2-cls@r56x84-c56x70', but the run's features "
                                                  "were made by 'dino/dinov2-cls@r56x84-c56x70'"):
        export_bundle(run.path, tmp_path / "b", onnx=False, vision_encoder=other)
    assert not (tmp_path / "b").exists()


def test_features_without_encoders_say_so(exported):
    _, result = exported
    p = runtime.load(result.out_dir)
    assert not p.has_encoders
    with pytest.raises(runtime.BundleError, match="no vision encoder in this bundle"):
        p.encode_image(np.zeros((1, 8, 8, 3), np.uint8))


def test_baked_params_export_runs_without_the_params_file(exported, tmp_path):
    run, _ = exported
    result = export_bundle(run.path, tmp_path / "b", onnx=False, jax_params="baked")
    assert result.manifest["policy"]["jax"]["params"] == "baked"
    with np.load(result.out_dir / bundle.EXAMPLE_FILE) as z:
        ins = {k[7:]: z[k] for k in z.files if k.startswith("inputs/")}
        want = z["outputs/waypoints"]
    np.testing.assert_allclose(runtime.load(result.out_dir)(**ins)["waypoints"], want, atol=1e-5)
    with pytest.raises(ExportError, match="--jax-params: expected one of arguments, baked, got 'inline'"):
        export_bundle(run.path, tmp_path / "c", onnx=False, jax_params="inline")
