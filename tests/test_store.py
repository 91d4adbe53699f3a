"""The feature store: round trip, truncation, fallback, dedup, validation, integrity, atomicity."""

import json
import pickle

import numpy as np
import pytest

from urbannav_jax.data import store as store_mod
from urbannav_jax.data import store_writer
from urbannav_jax.data.store import FeatureStore, StoreError, Target, open_splits
from urbannav_jax.data.store_writer import StoreWriter

D_V, D_T, STRIDE = 4, 3, 5


def walk(n_1hz: int, step: float = 0.5) -> np.ndarray:
    """(5 * n_1hz, 7) 5 Hz rows walking along +z at ``step`` metres per second, identity rotation."""
    p = np.zeros((STRIDE * n_1hz, 7))
    p[:, 2] = np.arange(STRIDE * n_1hz) * step / STRIDE
    p[:, 6] = 1.0
    return p


def frames(n: int, traj: int) -> np.ndarray:
    """Frame i of trajectory k has every feature equal to 100 k + i (exact in float16)."""
    return np.repeat((100 * traj + np.arange(n, dtype=np.float32))[:, None], D_V, axis=1)


def box():
    return (1.0, 2.0, 3.0, 4.0)


def text_fn(calls):
    """Text features encoding the string's length (so id order is checkable); records calls."""
    def fn(strings):
        calls.append(list(strings))
        return np.array([[len(s), 0, 1] for s in strings], dtype=np.float32)
    return fn


def write_small(path, calls=None, **kw):
    """Four trajectories: straight, NaN-truncated, missing frames, and a duplicate-string one."""
    calls = [] if calls is None else calls
    with StoreWriter(path, d_v=D_V, d_t=D_T, pose_stride=STRIDE,
                     encoders={"visual": "test-v", "text": "test-t"}, source={"test": True}, **kw) as w:
        w.add_trajectory("straight", walk(30), frames(30, 0),
                         [Target(20, "go to the red door", 3.0, box()), Target(10, "go to the tree", 8.0, box()),
                          Target(20, "go to the cafe", 12.0, box())])
        nan = walk(40)
        nan[7] = np.nan  # off the 1 Hz stride: invisible after [::5], as in the authors' code
        nan[STRIDE * 25] = np.nan  # 1 Hz row 25: the trajectory ends there
        nan[STRIDE * 33] = np.nan
        w.add_trajectory("nan", nan, frames(40, 1), [Target(30, "go to the tree", 2.0, box())])
        valid = np.ones(12, np.uint8)
        valid[[0, 4, 5]] = 0
        w.add_trajectory("missing", walk(12), frames(12, 2), [], frame_valid=valid)
        w.add_trajectory("short", walk(1), frames(3, 3), [Target(1, "go to the red door", 0.5, box())])
        w.finish(text_features=text_fn(calls))
    return FeatureStore.open(path)


@pytest.fixture
def small(tmp_path):
    calls = []
    return write_small(tmp_path / "s", calls), calls


def test_round_trip_tables(small):
    st, calls = small
    assert st.num_trajectories == 4 and (st.d_v, st.d_t, st.pose_stride) == (D_V, D_T, STRIDE)
    assert [st.traj_id(i) for i in range(4)] == ["straight", "nan", "missing", "short"]
    assert st.traj_index("missing") == 2
    assert st.manifest["encoders"] == {"visual": "test-v", "text": "test-t"}
    assert st.counts == {"trajectories": 4, "frames": 85, "pose_rows": 150 + 200 + 60 + 5,
                         "instructions": 3, "targets": 5, "goals": 4}
    np.testing.assert_array_equal(st.trajectory_poses(0), walk(30).astype(np.float32))
    # Identical strings are stored (and encoded) once, in first-seen order, in one call here.
    assert [st.instruction(i) for i in range(3)] == ["go to the red door", "go to the tree", "go to the cafe"]
    assert calls == [["go to the red door", "go to the tree", "go to the cafe"]]
    np.testing.assert_array_equal(st.text_features([0, 2])[:, 0], [18, 14])
    assert st.text.dtype == np.float16 and st.visual.dtype == np.float16
    # Targets sorted by (trajectory, t_g), label order kept within a goal; goals derived.
    np.testing.assert_array_equal(st.target_traj, [0, 0, 0, 1, 3])
    np.testing.assert_array_equal(st.target_goal, [10, 20, 20, 30, 1])
    np.testing.assert_array_equal(st.target_instr, [1, 0, 2, 1, 0])
    np.testing.assert_allclose(st.target_distance, [8, 3, 12, 2, 0.5])
    np.testing.assert_array_equal(st.target_bbox[0], box())
    np.testing.assert_array_equal(st.goal_traj, [0, 0, 1, 3])
    np.testing.assert_array_equal(st.goal_t, [10, 20, 30, 1])
    np.testing.assert_array_equal(st.goal_target_offset, [0, 1, 3, 4])
    np.testing.assert_array_equal(st.goal_target_count, [1, 2, 1, 1])
    st.verify()


def test_traj_len_truncates_at_first_nan_and_step_scale(small):
    st, _ = small
    np.testing.assert_array_equal(st.traj_len, [30, 25, 12, 1])
    np.testing.assert_allclose(st.traj_step_scale, [0.5, 0.5, 0.5, 0.0], rtol=1e-6)
    p = st.poses_1hz(1)
    assert p.shape == (25, 7) and np.isfinite(p).all()
    assert np.isnan(st.trajectory_poses(1)[7]).all()  # raw rows keep the NaN


def test_text_features_called_in_chunks(tmp_path, monkeypatch):
    monkeypatch.setattr(store_writer, "TEXT_CHUNK", 2)
    calls = []
    st = write_small(tmp_path / "s", calls)
    assert [len(c) for c in calls] == [2, 1]
    np.testing.assert_array_equal(st.text[:, 0], [18, 14, 14])


def test_text_features_as_array(tmp_path):
    with StoreWriter(tmp_path / "a", d_v=D_V, d_t=D_T) as w:
        w.add_trajectory("t", walk(5), frames(5, 0), [Target(2, "x", 1.0, box()), Target(3, "y", 1.0, box())])
        with pytest.raises(StoreError, match=r"expected \(2, d_t=3\)"):
            w.finish(text_features=np.zeros((3, D_T)))
    assert not (tmp_path / "a").exists()


def test_frame_fallback_walks_back_to_previous_available(small):
    st, _ = small
    # frames 0, 4, 5 missing; 12 frames: index 4 -> 3, 5 -> 3, 11 -> 11, past the end -> 11,
    # and frame 0 (nothing before it) -> the first available frame, 1.
    got = st.frame_features(2, [0, 1, 3, 4, 5, 6, 11, 12, 40])[:, 0]
    np.testing.assert_array_equal(got, 200 + np.array([1, 1, 3, 3, 3, 6, 11, 11, 11]))
    np.testing.assert_array_equal(st.frame_features(0, np.arange(3, 7))[:, 0], [3, 4, 5, 6])
    assert (st.visual[st.traj_frame_offset[2] + 4] == 0).all()  # a missing row is stored as zeros
    with pytest.raises(IndexError, match="negative"):
        st.frame_features(0, [-1])


def test_frame_rows_of_a_batch_are_each_trajectorys_fallback(small):
    st, _ = small
    # one call over rows of three trajectories (2 has frames 0, 4, 5 missing): each row reads
    # what frame_features reads for its own trajectory, never a neighbour's frame
    traj = np.array([2, 0, 2, 1, 2])
    idx = np.array([[0, 1, 4], [3, 29, 31], [5, 6, 12], [0, 1, 2], [11, 40, 3]])
    rows = st.frame_rows(traj, idx)
    for n in range(len(traj)):
        np.testing.assert_array_equal(st.visual[rows[n]], st.frame_features(int(traj[n]), idx[n]))
    np.testing.assert_array_equal(st.visual[rows][0, :, 0], 200 + np.array([1, 1, 3]))
    with pytest.raises(IndexError, match="negative"):
        st.frame_rows(np.array([0]), np.array([[-1, 0]]))


def test_frame_rows_when_every_frame_is_available(tmp_path):
    with StoreWriter(tmp_path / "a", d_v=D_V, d_t=D_T) as w:
        w.add_trajectory("t", walk(6), frames(6, 0), [Target(2, "x", 1.0, box())])
        w.add_trajectory("u", walk(4), frames(4, 1), [Target(2, "x", 1.0, box())])
        w.finish(text_features=np.zeros((1, D_T)))
    st = FeatureStore.open(tmp_path / "a")
    np.testing.assert_array_equal(st.frame_rows(np.array([1, 0]), np.array([[0, 3, 9], [5, 6, 0]])),
                                  [[6, 9, 9], [5, 5, 0]])  # past the end: the last frame


def test_pickles_without_arrays(small):
    st, _ = small
    _ = st.visual[0], st.poses[0]  # open some maps
    blob = pickle.dumps(st)
    assert len(blob) < 8000
    st2 = pickle.loads(blob)
    assert st2._maps == {}
    np.testing.assert_array_equal(st2.frame_features(0, [2]), st.frame_features(0, [2]))


@pytest.mark.parametrize("kwargs, match", [
    (dict(poses=np.zeros((10, 6))), r"trajectory 'bad': poses must have shape \(P, 7\)"),
    (dict(poses=np.zeros((10, 7))), r"trajectory 'bad': poses row 0 has a zero quaternion"),
    (dict(visual=np.zeros((5, D_V + 1))), r"trajectory 'bad': visual must have shape \(F >= 1, d_v=4\)"),
    (dict(visual=np.full((5, D_V), 1e6)), r"trajectory 'bad': visual row 0 is not finite in float16"),
    (dict(targets=[Target(5, "x", 1.0, box())]), r"trajectory 'bad': targets\[0\].t_g must be an int in \[0, 5\)"),
    (dict(targets=[Target(2.0, "x", 1.0, box())]), r"targets\[0\].t_g must be an int"),
    (dict(targets=[Target(2, "", 1.0, box())]), r"targets\[0\].instruction must be a non-empty str"),
    (dict(targets=[Target(2, "x", float("nan"), box())]), r"targets\[0\].distance must be a finite number"),
    (dict(targets=[Target(2, "x", 1.0, (1, 2, 3))]), r"targets\[0\].bbox must be 4 finite numbers"),
    (dict(targets=[(2, "x")]), r"targets\[0\] must be Target"),
    (dict(frame_valid=np.zeros(5)), r"trajectory 'bad': frame_valid marks every frame missing"),
    (dict(frame_valid=np.ones(4)), r"trajectory 'bad': frame_valid must be \(F=5,\)"),
])
def test_add_trajectory_validates(tmp_path, kwargs, match):
    args = dict(poses=walk(5), visual=frames(5, 0), targets=[], frame_valid=None) | kwargs
    with StoreWriter(tmp_path / "v", d_v=D_V, d_t=D_T) as w:
        with pytest.raises(StoreError, match=match):
            w.add_trajectory("bad", **args)
        w.add_trajectory("ok", walk(5), frames(5, 0))  # the writer stays usable after a rejection
        with pytest.raises(StoreError, match="'ok': added twice"):
            w.add_trajectory("ok", walk(5), frames(5, 0))
        w.finish(text_features=np.zeros((0, D_T)))
    assert FeatureStore.open(tmp_path / "v").num_trajectories == 1


def test_exception_inside_writer_leaves_nothing(tmp_path):
    path = tmp_path / "s"
    with pytest.raises(ZeroDivisionError):
        with StoreWriter(path, d_v=D_V, d_t=D_T) as w:
            w.add_trajectory("t", walk(5), frames(5, 0))
            raise ZeroDivisionError  # any exception inside the writer
    assert list(tmp_path.iterdir()) == []


def test_failing_text_encoder_leaves_nothing(tmp_path):
    def boom(strings):
        raise RuntimeError("encoder died")
    with pytest.raises(RuntimeError, match="encoder died"):
        with StoreWriter(tmp_path / "s", d_v=D_V, d_t=D_T) as w:
            w.add_trajectory("t", walk(5), frames(5, 0), [Target(1, "x", 1.0, box())])
            w.finish(text_features=boom)
    assert list(tmp_path.iterdir()) == []


def test_leaving_without_finish_is_an_error(tmp_path):
    with pytest.raises(StoreError, match="without finish"):
        with StoreWriter(tmp_path / "s", d_v=D_V, d_t=D_T) as w:
            w.add_trajectory("t", walk(5), frames(5, 0))
    assert list(tmp_path.iterdir()) == []


def test_existing_store_needs_overwrite(tmp_path):
    path = tmp_path / "s"
    write_small(path)
    with pytest.raises(StoreError, match="already exists"):
        StoreWriter(path, d_v=D_V, d_t=D_T)
    with StoreWriter(path, d_v=D_V, d_t=D_T, overwrite=True) as w:
        w.add_trajectory("only", walk(5), frames(5, 0))
        w.finish(text_features=np.zeros((0, D_T)))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s"]  # no temp or old copy left
    st = FeatureStore.open(path)
    assert st.num_trajectories == 1 and st.traj_id(0) == "only"
    assert st.num_goals == 0 and st.goal_t.shape == (0,)  # empty tables read fine


def test_open_missing_file(small):
    st, _ = small
    (st.path / "traj_len.bin").unlink()
    with pytest.raises(StoreError, match=r"traj_len\.bin: array file 'traj_len' is missing"):
        FeatureStore.open(st.path)


def test_open_truncated_file(small):
    st, _ = small
    f = st.path / "visual.bin"
    f.write_bytes(f.read_bytes()[:-2])
    with pytest.raises(StoreError, match=r"visual\.bin: truncated"):
        FeatureStore.open(st.path)
    f.write_bytes(f.read_bytes() + b"\0" * 6)
    with pytest.raises(StoreError, match=r"visual\.bin: wrong size"):
        FeatureStore.open(st.path)


def test_open_bad_manifest(small, tmp_path):
    st, _ = small
    m = st.path / "manifest.json"
    good = json.loads(m.read_text())
    m.write_text("{not json")
    with pytest.raises(StoreError, match=r"manifest\.json: not valid JSON"):
        FeatureStore.open(st.path)
    m.write_text(json.dumps(good | {"schema_version": 2}))
    with pytest.raises(StoreError, match=r"manifest\.json: schema_version 2"):
        FeatureStore.open(st.path)
    bad = json.loads(json.dumps(good))
    bad["arrays"]["poses"]["shape"] = [good["counts"]["pose_rows"], 6]
    m.write_text(json.dumps(bad))
    with pytest.raises(StoreError, match=r"arrays\.poses is float32 \[415, 6\], expected float32 \[415, 7\]"):
        FeatureStore.open(st.path)
    m.unlink()
    with pytest.raises(StoreError, match="manifest missing"):
        FeatureStore.open(st.path)
    with pytest.raises(StoreError, match="directory missing"):
        FeatureStore.open(tmp_path / "nowhere")


def test_verify_catches_a_flipped_byte(small):
    st, _ = small
    f = st.path / "poses.bin"
    raw = bytearray(f.read_bytes())
    raw[100] ^= 0x01
    f.write_bytes(bytes(raw))
    reopened = FeatureStore.open(st.path)  # sizes are fine: only the hash can tell
    with pytest.raises(StoreError, match=r"poses\.bin: SHA-256 mismatch"):
        reopened.verify()


def test_open_splits(tmp_path):
    write_small(tmp_path / "train")
    write_small(tmp_path / "test_seen")
    stores = open_splits(tmp_path, ["train", "test_seen"])
    assert set(stores) == {"train", "test_seen"} and stores["train"].num_goals == 4


# ----------------------------------------------------------------------------- integrity records


def _rewrite_in_place(f, offset: int, data: bytes) -> None:
    """Overwrite bytes without changing the size, as a careless copy or a bad disk would."""
    with open(f, "r+b") as fh:
        fh.seek(offset)
        fh.write(data)


def test_first_use_hashes_once_then_only_changed_files(small):
    st, _ = small
    first = st.check_integrity("first_use")
    assert first.hashed_files == len(st.manifest["arrays"]) and first.unchanged_files == 0
    record = json.loads((st.path / store_mod.VERIFIED).read_text())["files"]
    assert set(record) == {m["file"] for m in st.manifest["arrays"].values()}
    again = FeatureStore.open(st.path).check_integrity("first_use")
    assert again.hashed_files == 0 and again.unchanged_files == first.hashed_files
    assert st.check_integrity("always").hashed_files == first.hashed_files
    assert st.check_integrity("never").hashed_files == 0


def test_store_overwritten_in_place_fails_first_use_after_a_clean_record(small):
    st, _ = small
    st.check_integrity("first_use")
    f = st.path / "visual.bin"
    _rewrite_in_place(f, 0, np.full(D_V, 7, np.float16).tobytes())  # same size, other bytes
    with pytest.raises(StoreError, match=r"visual\.bin: SHA-256 mismatch for array 'visual'.*overwritten in place"):
        FeatureStore.open(st.path).check_integrity("first_use")
    with pytest.raises(StoreError, match="SHA-256 mismatch"):
        st.verify()


def _nan_in_place(st, name: str, row: int, value=np.nan) -> None:
    """Write a non-finite value into an array and re-sign the manifest: a foreign writer's store."""
    meta = st.manifest["arrays"][name]
    f = st.path / meta["file"]
    a = np.fromfile(f, dtype=np.dtype(meta["dtype"]).newbyteorder("<")).reshape(meta["shape"])
    a[row, 0] = value
    a.tofile(f)
    import hashlib

    manifest = json.loads((st.path / store_mod.MANIFEST).read_text())
    manifest["arrays"][name]["sha256"] = hashlib.sha256(f.read_bytes()).hexdigest()
    (st.path / store_mod.MANIFEST).write_text(json.dumps(manifest))


@pytest.mark.parametrize("name, row, value, where", [
    ("visual", 31, np.nan, r"row 31 \(trajectory 'nan' frame 1\) holds NaN or inf"),
    ("text", 1, np.inf, r"row 1 \(instruction 1 \('go to the tree'\)\) holds NaN or inf"),
    ("poses", 3, np.inf, r"row 3 \(trajectory 'straight' 5 Hz pose row 3\) holds inf"),
    ("poses", 150 + 5 * 24, np.nan, r"row 270 \(trajectory 'nan' 5 Hz pose row 120\) holds inf, or NaN before"),
])
def test_non_finite_values_name_array_trajectory_and_row(small, name, row, value, where):
    st, _ = small
    _nan_in_place(st, name, row, value)
    with pytest.raises(StoreError, match=f"array '{name}' {where}"):
        FeatureStore.open(st.path).check_integrity("first_use")


def test_nan_after_a_trajectorys_end_is_normal(small):
    st, _ = small
    _nan_in_place(st, "poses", 150 + 5 * 30, np.nan)  # after the first NaN at 1 Hz row 25
    FeatureStore.open(st.path).check_integrity("always")


def test_writer_refuses_inf_poses(tmp_path):
    p = walk(10)
    p[12, 1] = np.inf
    with StoreWriter(tmp_path / "s", d_v=D_V, d_t=D_T) as w:
        with pytest.raises(StoreError, match="poses row 12 column 1 is infinite"):
            w.add_trajectory("a", p, frames(10, 0))
        w.abort()


def test_corrupt_step_scale_is_caught_at_open(small):
    st, _ = small
    meta = st.manifest["arrays"]["traj_step_scale"]
    f = st.path / meta["file"]
    a = np.fromfile(f, dtype="<f4")
    a[2] = np.inf
    a.tofile(f)
    with pytest.raises(StoreError, match=r"'traj_step_scale' row 2 \(trajectory 'missing'\) is inf"):
        FeatureStore.open(st.path)


def test_read_only_store_is_checked_but_not_recorded(small, monkeypatch):
    st, _ = small

    def refuse(*a, **k):
        raise PermissionError("read-only file system")

    monkeypatch.setattr(store_mod.atomic, "write_text", refuse)
    with pytest.warns(UserWarning, match="verification not recorded"):
        report = st.check_integrity("first_use")
    assert report.hashed_files > 0 and not (st.path / store_mod.VERIFIED).exists()


def test_corrupt_traj_len_is_caught_at_open(small):
    st, _ = small
    f = st.path / "traj_len.bin"
    a = np.fromfile(f, dtype="<i8")
    a[0] = 10_000
    a.tofile(f)
    with pytest.raises(StoreError, match=r"'traj_len' row 0 \(trajectory 'straight'\) is 10000, expected 0\.\.30"):
        FeatureStore.open(st.path)
