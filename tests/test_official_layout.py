"""Reader, validator and split files of the official UrbanNav layout (urbannav_jax.official)."""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
from official_fixtures import FAULTS, make_official_dataset

from urbannav_jax.official.layout import (
    LABELS,
    TRAJ_DATA,
    Kind,
    LayoutError,
    frame_name,
    list_trajectory_ids,
    parse_labels,
    parse_traj_data,
    read_trajectory,
    scan_frames,
    truncated_length,
)
from urbannav_jax.official.splits import SplitFileError, load_split, save_split
from urbannav_jax.official.validate import ValidationError, main, validate_dataset

N_FRAMES = 40
# shared/ sits beside the checkout (in CI too: a fresh clone with a copy of shared/ beside it).
OFFICIAL_SPLITS = Path(os.environ.get(
    "URBANNAV_OFFICIAL_SPLITS",
    Path(__file__).resolve().parents[2] / "shared" / "reference" / "official_splits"))

# Where each injected fault must be reported (a substring of Problem.where); "" = no field.
EXPECTED_WHERE = {
    "unparsable_row": "line 3",
    "wrong_column_count": "line 5",
    "invalid_json": "line 1 column",
    "empty_labels": "top level",
    "bad_label_entry": "field 'distance'",
    "goal_outside": f"key '{N_FRAMES + 3:04d}'",
    "goal_without_frame": "key '",
    "nan_row": f"line {5 * (3 * N_FRAMES // 4) + 1}",
}


@pytest.fixture(scope="module")
def faulty(tmp_path_factory):
    """Every fault in its own trajectory, plus two clean ones at the end."""
    fx = make_official_dataset(tmp_path_factory.mktemp("official"), n_traj=len(FAULTS) + 2,
                               n_frames=N_FRAMES, seed=3, faults=list(FAULTS))
    report = validate_dataset(fx.data_dir, fx.split_files["train"],
                              report_path=fx.root / "report" / "validation.json")
    return fx, report


def _traj_with(fx, fault: str) -> str:
    return next(t for t, names in fx.faults.items() if fault in names)


# --------------------------------------------------------------------------- reader


def test_read_clean_trajectory_matches_the_files(tmp_path):
    fx = make_official_dataset(tmp_path, n_traj=2, n_frames=N_FRAMES, seed=1)
    traj = read_trajectory(fx.data_dir, fx.traj_ids[1])
    directory = fx.data_dir / fx.traj_ids[1]
    raw = np.loadtxt(directory / TRAJ_DATA)
    np.testing.assert_array_equal(traj.t, raw[:, 0])
    np.testing.assert_array_equal(traj.poses, raw[:, 1:])
    assert traj.poses.shape == (N_FRAMES * 5, 7) and traj.poses.dtype == np.float64
    np.testing.assert_array_equal(traj.poses[0], [0, 0, 0, 0, 0, 0, 1])  # first pose = origin
    assert traj.len_1hz == N_FRAMES and traj.poses_1hz.shape == (N_FRAMES, 7)
    assert [p.name for p in traj.frame_paths] == [frame_name(i) for i in range(N_FRAMES)]
    labels = json.loads((directory / LABELS).read_text())
    expected = [(int(k), e["prompt"], e["distance"], tuple(map(float, e["bbox"])))
                for k in sorted(labels) for e in labels[k]]
    assert [tuple(e) for e in traj.labels] == expected
    from urbannav_jax.data import store  # a broken store module fails this test, never skips it
    target = store.Target(*traj.labels[0])  # positional conversion for the store writer
    assert (target.instruction, target.distance) == (traj.labels[0].prompt, traj.labels[0].distance)
    assert traj.goals == tuple(sorted(int(k) for k in labels))
    assert traj.warnings == ()


def test_nan_row_truncates_and_is_not_a_fault(tmp_path):
    fx = make_official_dataset(tmp_path, n_traj=1, n_frames=N_FRAMES, faults=["nan_row"])
    traj = read_trajectory(fx.data_dir, fx.traj_ids[0])
    kept = 3 * N_FRAMES // 4
    assert traj.len_1hz == kept == truncated_length(traj.poses)
    assert np.isnan(traj.poses[5 * kept]).all()  # raw rows are kept as in the file
    assert not np.isnan(traj.poses_1hz).any()
    kinds = [p.kind for p in traj.warnings]
    assert kinds[0] == Kind.NAN_TRUNCATED and traj.warnings[0].where == EXPECTED_WHERE["nan_row"]
    after = [e.t_g for e in traj.labels if e.t_g >= kept]
    assert kinds.count(Kind.GOAL_AFTER_NAN) == len(set(after)) > 0


def test_truncation_uses_the_1hz_grid():
    poses = np.zeros((20, 7))
    poses[7] = np.nan  # between 1 Hz rows 5 and 10: the sampler never sees it
    assert truncated_length(poses, 5) == 4
    poses[10] = np.nan
    assert truncated_length(poses, 5) == 2


def test_read_raises_layout_error_naming_file_and_line(tmp_path):
    fx = make_official_dataset(tmp_path, n_traj=1, faults=["unparsable_row"])
    with pytest.raises(LayoutError, match=r"traj_data\.txt \(line 3\): column 'z': 'abc'") as e:
        read_trajectory(fx.data_dir, fx.traj_ids[0])
    assert e.value.problem.kind == Kind.UNPARSABLE_ROW


@pytest.mark.parametrize("text, kind, where", [
    ("0 0 0 0 0 0 0 1\n\n0.2 0 0 inf 0 0 0 1\n", Kind.NON_FINITE_VALUE, "line 3"),
    ("0 0 0 0 0 0 0 1 9\n", Kind.WRONG_COLUMN_COUNT, "line 1"),
    ("0,0,0,0,0,0,0,1\n", Kind.WRONG_COLUMN_COUNT, "line 1"),
    ("\n\n", Kind.EMPTY_POSES, ""),
])
def test_traj_data_parse_errors(tmp_path, text, kind, where):
    path = tmp_path / TRAJ_DATA
    path.write_text(text)
    table, problems = parse_traj_data(path, "v_0000")
    assert table is None and [(p.kind, p.where) for p in problems] == [(kind, where)]


def test_traj_data_blank_lines_keep_file_line_numbers(tmp_path):
    path = tmp_path / TRAJ_DATA
    path.write_text("0 0 0 0 0 0 0 1\n\n0.2 nan nan nan nan nan nan nan\n")
    table, problems = parse_traj_data(path, "v_0000")
    assert problems == [] and table.lines.tolist() == [1, 3] and table.poses.shape == (2, 7)


_ENTRY = {"prompt": "walk to the cafe", "bbox": [1, 2, 30, 40], "distance": 4.5}


@pytest.mark.parametrize("labels, kind, where", [
    ([], Kind.BAD_LABEL_STRUCTURE, "top level"),
    ({"12": [_ENTRY]}, Kind.BAD_LABEL_KEY, "key '12'"),
    ({"00a1": [_ENTRY]}, Kind.BAD_LABEL_KEY, "key '00a1'"),
    ({"0012": _ENTRY}, Kind.BAD_LABEL_STRUCTURE, "key '0012'"),
    ({"0012": []}, Kind.EMPTY_LABELS, "key '0012'"),
    ({"0012": ["cafe"]}, Kind.BAD_LABEL_ENTRY, "key '0012' entry 0"),
    ({"0012": [{**_ENTRY, "prompt": " "}]}, Kind.BAD_LABEL_ENTRY, "entry 0 field 'prompt'"),
    ({"0012": [{**_ENTRY, "bbox": [1, 2, 3]}]}, Kind.BAD_LABEL_ENTRY, "entry 0 field 'bbox'"),
    ({"0012": [{**_ENTRY, "bbox": [1, 2, "3", 4]}]}, Kind.BAD_LABEL_ENTRY, "field 'bbox'"),
    ({"0012": [_ENTRY, {**_ENTRY, "distance": True}]}, Kind.BAD_LABEL_ENTRY,
     "entry 1 field 'distance'"),
    ({"0012": [{**_ENTRY, "distance": -1}]}, Kind.BAD_LABEL_ENTRY, "field 'distance'"),
    ({"0012": [{"bbox": [1, 2, 3, 4], "distance": 1}]}, Kind.BAD_LABEL_ENTRY, "field 'prompt'"),
])
def test_label_errors(tmp_path, labels, kind, where):
    path = tmp_path / LABELS
    path.write_text(json.dumps(labels))
    entries, problems = parse_labels(path, "v_0000")
    errors = [p for p in problems if p.severity == "error"]
    assert len(errors) == 1 and errors[0].kind == kind and where in errors[0].where
    assert errors[0].file == LABELS and errors[0].traj_id == "v_0000"


def test_label_unordered_bbox_is_a_warning(tmp_path):
    path = tmp_path / LABELS
    path.write_text(json.dumps({"0003": [{**_ENTRY, "bbox": [30, 2, 1, 40]}]}))
    entries, problems = parse_labels(path, "v_0000")
    assert len(entries) == 1 and [(p.kind, p.severity) for p in problems] == [
        (Kind.BBOX_UNORDERED, "warning")]


def test_label_duplicate_keys_are_errors(tmp_path):
    path = tmp_path / LABELS
    path.write_text(f'{{"0003": [{json.dumps(_ENTRY)}], "0003": [{json.dumps(_ENTRY)}]}}')
    _, problems = parse_labels(path, "v_0000")
    assert [(p.kind, p.where) for p in problems] == [(Kind.BAD_LABEL_STRUCTURE, "key '0003'")]


def test_frame_gaps_are_runs_and_stray_jpgs_warnings(tmp_path):
    fx = make_official_dataset(tmp_path, n_traj=1, n_frames=N_FRAMES)
    directory = fx.data_dir / fx.traj_ids[0]
    for k in (3, 4, 5, 9):
        (directory / frame_name(k)).unlink()
    (directory / "cover.jpg").write_bytes(b"x")
    frames, problems = scan_frames(directory, fx.traj_ids[0])
    assert len(frames) == N_FRAMES - 4
    assert [(p.kind, p.file, p.where, p.severity) for p in problems] == [
        (Kind.BAD_FRAME_NAME, "cover.jpg", "", "warning"),
        (Kind.MISSING_FRAME, "0003.jpg", "frames 0003..0005 (3 missing)", "error"),
        (Kind.MISSING_FRAME, "0009.jpg", "", "error")]


def test_list_trajectory_ids_skips_hidden_and_files(tmp_path):
    fx = make_official_dataset(tmp_path, n_traj=3)
    (fx.data_dir / ".abc_0000.tmp-12").mkdir()
    (fx.data_dir / "notes.txt").write_text("x")
    assert list_trajectory_ids(fx.data_dir) == sorted(fx.traj_ids)


# --------------------------------------------------------------------------- validator


@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_each_fault_is_reported_with_id_file_and_field(faulty, fault):
    fx, report = faulty
    traj_id = _traj_with(fx, fault)
    kind, file = FAULTS[fault]
    if fault == "nan_row":
        assert traj_id in report.good
        found = [p for p in report.warnings if p.traj_id == traj_id and p.kind == kind]
    else:
        assert traj_id not in report.good
        found = [p for p in report.bad[traj_id] if p.kind == kind]
    assert found, f"{fault}: no {kind} reported for {traj_id}"
    assert found[0].file == file
    assert EXPECTED_WHERE.get(fault, "") in found[0].where
    assert traj_id in str(found[0]) and (file in str(found[0]))


def test_report_partitions_the_split_and_counts(faulty):
    fx, report = faulty
    assert report.good == list(fx.clean_ids)  # split order
    assert set(report.bad) == set(fx.traj_ids) - set(fx.clean_ids)
    assert all(report.bad.values())  # every skipped trajectory has its reasons
    counts = report.counts()
    assert sum(counts["errors"].values()) == len(report.errors)
    assert counts["error_trajectories"]["unreadable_image"] == 3
    assert counts["error_trajectories"]["missing_file"] == 2
    assert counts["warnings"]["nan_truncated"] == 1
    # goal_outside is beyond both the poses and the frames: two reasons, both listed
    both = {p.kind for p in report.bad[_traj_with(fx, "goal_outside")]}
    assert both == {Kind.GOAL_OUTSIDE_POSES, Kind.GOAL_OUTSIDE_FRAMES}


def test_report_files_are_written(faulty):
    fx, report = faulty
    folder = fx.root / "report"
    saved = json.loads((folder / "validation.json").read_text())
    assert saved["n_requested"] == len(fx.traj_ids)
    assert saved["n_good"] == len(report.good) and saved["good"] == report.good
    assert saved["counts"] == report.counts()
    assert saved["bad"][_traj_with(fx, "unparsable_row")][0]["where"] == "line 3"
    summary = (folder / "validation.txt").read_text()
    assert f"{len(report.good)} good, {len(report.bad)} bad (skipped)" in summary
    assert all(t in summary for t in report.bad)  # the file lists every skipped trajectory
    assert sorted(p.name for p in folder.iterdir()) == ["validation.json", "validation.txt"]


def test_strict_raises_at_the_first_error(tmp_path):
    fx = make_official_dataset(tmp_path, n_traj=4, faults=[("nan_row", 0), ("wrong_column_count", 2),
                                                           ("invalid_json", 2), ("missing_label", 3)])
    with pytest.raises(ValidationError) as e:
        validate_dataset(fx.data_dir, fx.text_split_files["train"], strict=True)
    first = validate_dataset(fx.data_dir, list(fx.traj_ids)).bad[fx.traj_ids[2]][0]
    assert e.value.problem == first and str(first) in str(e.value)
    assert first.kind == Kind.WRONG_COLUMN_COUNT and first.where == "line 5"


def test_image_check_modes(tmp_path):
    fx = make_official_dataset(tmp_path, n_traj=2, faults=["truncated_image"])
    # A file with valid JPEG markers around garbage passes the header check; decoding catches it.
    fake = fx.data_dir / fx.traj_ids[1] / frame_name(6)
    fake.write_bytes(b"\xff\xd8\xff\xe0" + os.urandom(500) + b"\xff\xd9")
    header = validate_dataset(fx.data_dir, None, check_images="header")
    decode = validate_dataset(fx.data_dir, None, check_images="decode")
    none = validate_dataset(fx.data_dir, None, check_images=False)
    assert sorted(header.bad) == [fx.traj_ids[0]]
    assert sorted(decode.bad) == sorted(fx.traj_ids)
    assert decode.bad[fx.traj_ids[1]][0].file == frame_name(6)
    assert none.bad == {}
    with pytest.raises(ValueError, match="check_images"):
        validate_dataset(fx.data_dir, None, check_images="fast")


def test_bad_ids_and_duplicates(tmp_path):
    fx = make_official_dataset(tmp_path, n_traj=2)
    ids = [fx.traj_ids[0], "../escape", fx.traj_ids[0], fx.traj_ids[1]]
    report = validate_dataset(fx.data_dir, ids, workers=2)
    assert report.good == list(fx.traj_ids) and report.n_requested == 4
    assert [p.kind for p in report.bad["../escape"]] == [Kind.BAD_ID]
    assert [(p.kind, p.where) for p in report.warnings] == [(Kind.DUPLICATE_ID, "split item 2")]


def test_threads_give_the_same_report(faulty):
    fx, report = faulty
    threaded = validate_dataset(fx.data_dir, fx.split_files["train"], workers=4)
    assert threaded.to_dict() == report.to_dict()


def test_cli(tmp_path, capsys):
    fx = make_official_dataset(tmp_path, n_traj=3, faults=[("missing_frame", 1)])
    out = tmp_path / "r" / "report.json"
    assert main([str(fx.data_dir), "--split", str(fx.split_files["train"]),
                 "--report", str(out)]) == 1
    assert "missing_frame" in capsys.readouterr().out
    assert json.loads(out.read_text())["n_bad"] == 1 and out.with_suffix(".txt").is_file()
    assert main([str(fx.data_dir), "--strict"]) == 2
    assert "0005.jpg" in capsys.readouterr().err
    clean = make_official_dataset(tmp_path / "clean", n_traj=2)
    assert main([str(clean.data_dir), "--images", "decode"]) == 0


# --------------------------------------------------------------------------- split files


@pytest.mark.skipif(not OFFICIAL_SPLITS.is_dir(), reason="official split files not available")
def test_real_official_splits_load_with_their_sizes():
    sizes = {name: len(load_split(OFFICIAL_SPLITS / f"urbannav_{name}_data.pkl"))
             for name in ("train", "test_seen", "test_unseen")}
    assert sizes == {"train": 38_132, "test_seen": 4_215, "test_unseen": 4_661}
    ids = load_split(OFFICIAL_SPLITS / "urbannav_test_seen_data.pkl")
    assert len(set(ids)) == len(ids) and all(i[-5] == "_" and i[-4:].isdigit() for i in ids)


def test_split_formats_are_detected_by_content(tmp_path):
    ids = ["aEXSCZcRVKo_0079", "-UMU-KrUZrj_0073", "FhMDKr_c_EU_0198"]
    for name, fmt in [("a.txt", "pickle"), ("b.pkl", "text"), ("c.list", None)]:
        assert load_split(save_split(tmp_path / name, ids, format=fmt)) == ids
    (tmp_path / "crlf.txt").write_bytes(b"\r\n".join(i.encode() for i in ids) + b"\r\n\r\n")
    assert load_split(tmp_path / "crlf.txt") == ids
    for protocol in (0, 1, 2, 5):
        (tmp_path / "p.pkl").write_bytes(pickle.dumps(tuple(ids), protocol=protocol))
        assert load_split(tmp_path / "p.pkl") == ids
    assert not list(tmp_path.glob(".*tmp*"))  # atomic writes leave no temp files


class _Exploit:
    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (os.mkdir, (self.marker,))


def test_split_pickle_with_globals_is_refused(tmp_path):
    marker = tmp_path / "pwned"
    (tmp_path / "evil.pkl").write_bytes(pickle.dumps(["a_0000", _Exploit(str(marker))]))
    with pytest.raises(SplitFileError, match=r"evil\.pkl.*refusing global"):
        load_split(tmp_path / "evil.pkl")
    assert not marker.exists()


@pytest.mark.parametrize("payload, message", [
    (b"", "empty file"),
    (pickle.dumps({"train": ["a_0000"]}), "holds dict"),
    (pickle.dumps(["a_0000", 7]), "item 1 is int"),
    (pickle.dumps(["a_0000", "../../etc"]), "item 1 '../../etc' is not a valid"),
    (b"a_0000\nb 0001\n", r"neither a text list of ids \(line 2: 'b 0001'"),
    (b"\x00\xff\x13garbage", "neither a text list"),
    (b"\x80\x04truncated", "not a loadable pickle"),
])
def test_bad_split_files(tmp_path, payload, message):
    path = tmp_path / "split.bin"
    path.write_bytes(payload)
    with pytest.raises(SplitFileError, match=message) as e:
        load_split(path)
    assert str(path) in str(e.value)


def test_a_missing_split_file_is_named(tmp_path):
    from urbannav_jax.official.splits import SplitFileError, load_split

    with pytest.raises(SplitFileError, match=r"nosplit.txt: no such split file$"):
        load_split(tmp_path / "nosplit.txt")
    with pytest.raises(SplitFileError, match=r"no such split file \(a folder\)"):
        load_split(tmp_path)
