"""curate/trajectories.py: VO pose files -> traj_data.txt per clip, read back by official/layout.py."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from urbannav_jax.config import CurateConfig
from urbannav_jax.curate import trajectories as tr
from urbannav_jax.data.geometry import poses_to_matrices, quat_to_matrix
from urbannav_jax.official.layout import TRAJ_DATA, parse_traj_data, truncated_length

CLIP_S = 12.0  # short clips keep the files small; the code reads the length from the config
CFG = CurateConfig(traj_clip_seconds=CLIP_S)


def yaw_quat(theta):
    """Camera-to-world rotation about the world's vertical (y) axis, scalar-last."""
    theta = np.asarray(theta, dtype=np.float64)
    return np.stack([np.zeros_like(theta), np.sin(theta / 2), np.zeros_like(theta), np.cos(theta / 2)], axis=-1)


def walk(t):
    """A walker on the video clock: a curving path, yaw turning at 0.05 rad/s, a small pitch wobble."""
    t = np.asarray(t, dtype=np.float64)
    pos = np.stack([np.sin(0.1 * t) * 5, 0.02 * np.sin(t), 1.3 * t], axis=-1)
    yaw = yaw_quat(0.05 * t)
    roll = np.stack([np.sin(0.01 * t), np.zeros_like(t), np.zeros_like(t), np.cos(0.01 * t)], axis=-1)
    q = tr.quat_multiply(yaw, roll)  # a pitch about camera x, so the rotation is not a pure yaw
    return np.concatenate([pos, q], axis=1)


def make_clips(root: Path, video: str, n_clips: int, frames: int = int(CLIP_S)) -> None:
    for c in range(n_clips):
        d = root / f"{video}_{c:04d}"
        d.mkdir(parents=True)
        for k in range(frames):
            (d / f"{k:04d}.jpg").write_bytes(b"")  # the importer counts frames, it never decodes them


def expected_clip(poses_video_Nx7, rows_per_clip, clip):
    """Independent reference: 4x4 matrices and np.linalg.inv, row k of the clip = sample clip*rows + k."""
    m = poses_to_matrices(poses_video_Nx7[clip * rows_per_clip:(clip + 1) * rows_per_clip])
    return np.linalg.inv(m[0]) @ m


def read_back(path: Path):
    table, problems = parse_traj_data(path, path.parent.name)
    assert table is not None, problems
    return table


def assert_matches(table, expected_Mx4x4):
    got = poses_to_matrices(table.poses)
    np.testing.assert_allclose(got[:, :3, 3], expected_Mx4x4[:, :3, 3], atol=1e-6)
    np.testing.assert_allclose(got[:, :3, :3], expected_Mx4x4[:, :3, :3], atol=1e-6)


def write_tum(path: Path, t, poses, header="# t x y z qx qy qz qw\n"):
    body = "".join(" ".join(repr(float(v)) for v in (tk, *row)) + "\n" for tk, row in zip(t, poses))
    path.write_text(header + body)


def test_tum_round_trip_splits_a_video_into_clips(tmp_path):
    make_clips(tmp_path / "clips", "vidA", 2)
    t = np.arange(0, 2 * CLIP_S * 5) / 5.0  # 5 Hz on the video clock, both clips
    poses = walk(t)
    write_tum(tmp_path / "vidA.txt", t, poses)
    done = tr.import_poses(tmp_path / "vidA.txt", tmp_path / "clips", cfg=CFG)
    assert [c.clip_id for c in done] == ["vidA_0000", "vidA_0001"]
    assert [(c.rows, c.nan_rows) for c in done] == [(60, 0), (60, 0)]
    for c in (0, 1):
        table = read_back(tmp_path / "clips" / f"vidA_{c:04d}" / TRAJ_DATA)
        np.testing.assert_allclose(table.t, np.arange(60) / 5.0)  # the clip's own clock, t=0 at its start
        np.testing.assert_allclose(table.poses[0], [0, 0, 0, 0, 0, 0, 1], atol=1e-12)  # first pose = origin
        assert_matches(table, expected_clip(poses, 60, c))


def colmap_lines(frames, poses_c2w, names=True):
    """World-to-camera images.txt lines (COLMAP's convention) from camera-to-world poses."""
    out = ["# Image list with two lines of data per image:",
           "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME"]
    for i, (f, p) in enumerate(zip(frames, poses_c2w)):
        r = quat_to_matrix(p[3:])
        t = -r.T @ p[:3]
        values = [p[6], -p[3], -p[4], -p[5], *t]  # QW QX QY QZ of the inverse rotation, then TX TY TZ
        name = f" frames/frame_{f:06d}.jpg" if names else ""
        out.append(f"{i + 1} " + " ".join(repr(float(v)) for v in values) + f" 1{name}")
        out.append("" if i % 2 else "10.5 20.5 -1 11.0 3.0 7")
    return out


@pytest.mark.parametrize("names", [True, False], ids=["named", "dpvo_nameless"])
def test_colmap_round_trip_inverts_world_to_camera(tmp_path, names):
    make_clips(tmp_path / "clips", "vidB", 1)
    fps = 30.0
    frames = np.arange(0, int(CLIP_S * fps) + 1, 6)  # every 6th frame of a 30 FPS video: 5 Hz
    poses = walk(frames / fps)
    if names:  # images.txt need not be in frame order
        order = np.random.default_rng(0).permutation(len(frames))
        lines = colmap_lines(frames[order], poses[order], names=True)
    else:  # DPVO's nameless file: the image id (1-based, stream order) gives the frame, a 5 FPS stream
        lines = colmap_lines(np.arange(len(frames)), poses, names=False)
        fps = 5.0
    path = tmp_path / "sparse" / "images.txt"
    path.parent.mkdir()
    path.write_text("\n".join(lines) + "\n")
    tr.import_poses(path, tmp_path / "clips", video_id="vidB", clock=tr.FrameClock("frames", fps), cfg=CFG)
    table = read_back(tmp_path / "clips" / "vidB_0000" / TRAJ_DATA)
    assert_matches(table, expected_clip(poses, 60, 0))


def test_csv_round_trip_with_named_columns(tmp_path):
    make_clips(tmp_path / "clips", "vidC", 1)
    t = np.arange(0, CLIP_S * 5) / 5.0
    poses = walk(t)
    rows = ["QW,qx,TX,ty,tz,qy,qz,timestamp,valid,comment"]
    for tk, p in zip(t.tolist(), poses.tolist()):
        rows.append(f"{p[6]!r},{p[3]!r},{p[0]!r},{p[1]!r},{p[2]!r},{p[4]!r},{p[5]!r},{tk!r},1,ok")
    (tmp_path / "vidC.csv").write_text("\n".join(rows) + "\n")
    tr.import_poses(tmp_path / "vidC.csv", tmp_path / "clips", cfg=CFG)
    assert_matches(read_back(tmp_path / "clips" / "vidC_0000" / TRAJ_DATA), expected_clip(poses, 60, 0))


def test_resampling_is_linear_in_position_and_slerp_in_rotation(tmp_path):
    make_clips(tmp_path / "clips", "vidD", 1)
    t_in = np.arange(0, CLIP_S + 0.5, 0.5)  # 2 Hz input
    pos = np.stack([0.3 * t_in, np.zeros_like(t_in), 1.1 * t_in], axis=1)  # constant velocity
    poses = np.concatenate([pos, yaw_quat(0.2 * t_in)], axis=1)  # constant yaw rate
    write_tum(tmp_path / "vidD.txt", t_in, poses)
    tr.import_poses(tmp_path / "vidD.txt", tmp_path / "clips", cfg=CFG)
    table = read_back(tmp_path / "clips" / "vidD_0000" / TRAJ_DATA)
    t_out = np.arange(60) / 5.0
    truth = poses_to_matrices(np.concatenate([np.stack([0.3 * t_out, 0 * t_out, 1.1 * t_out], 1),
                                              yaw_quat(0.2 * t_out)], 1))
    assert_matches(table, truth)  # the first input pose is identity-rotated at the origin already


def test_gaps_lost_poses_and_the_end_become_nan_rows(tmp_path):
    make_clips(tmp_path / "clips", "vidE", 1)
    t = np.arange(0, 10.0, 0.2)  # ends at 9.8 s: rows after it cannot be had (no extrapolation)
    poses = walk(t)
    poses[10] = np.nan  # tracking lost at t = 2.0 s
    poses[30, 3:] = 0.0  # a zero quaternion marks lost tracking too (t = 6.0 s)
    keep = (t < 7.0) | (t > 8.5)  # a 1.6 s gap: above gap_max_s=1.0
    write_tum(tmp_path / "vidE.txt", t[keep], poses[keep])
    tr.import_poses(tmp_path / "vidE.txt", tmp_path / "clips", cfg=CFG)
    table = read_back(tmp_path / "clips" / "vidE_0000" / TRAJ_DATA)
    nan_rows = np.flatnonzero(np.isnan(table.poses).any(axis=1))
    row_t = np.arange(60) / 5.0
    expected = np.flatnonzero(np.isclose(row_t, 2.0) | np.isclose(row_t, 6.0) | ((row_t > 6.9) & (row_t < 8.5))
                              | (row_t > 9.85))
    np.testing.assert_array_equal(nan_rows, expected)
    assert truncated_length(table.poses) == 2  # the sampler's 1 Hz poses stop at t = 2 s, as in the release


def test_a_gap_within_the_limit_is_interpolated(tmp_path):
    make_clips(tmp_path / "clips", "vidF", 1)
    t = np.arange(0, CLIP_S + 1, 0.2)
    keep = (t < 3.0) | (t > 3.7)  # 0.8 s gap < gap_max_s
    write_tum(tmp_path / "vidF.txt", t[keep], walk(t[keep]))
    done = tr.import_poses(tmp_path / "vidF.txt", tmp_path / "clips", cfg=CFG)
    assert done[0].nan_rows == 0


def test_dpvo_frame_numbers_on_the_video_clock():
    raw = tr.RawPoses(Path("x.txt"), np.array([0.0, 1.0, 2.0]), "time", np.zeros((3, 7)), np.arange(3))
    # DPVO on a 30 FPS video with --stride=6 --skip=0 keeps decoded frames 5, 11, 17
    seconds = tr.FrameClock("frames", 30.0, frame_step=6, frame_offset=5).seconds(raw)
    np.testing.assert_allclose(seconds, [5 / 30, 11 / 30, 17 / 30])
    with pytest.raises(tr.PoseFileError, match="--fps"):
        tr.FrameClock("frames").seconds(raw)


def test_frame_numbers_taken_for_seconds_is_caught(tmp_path):
    make_clips(tmp_path / "clips", "vidG", 1)
    t = np.arange(0, 3000, 6.0)  # frame numbers of a 100 s video, read as seconds
    write_tum(tmp_path / "vidG.txt", t, walk(t / 30))
    with pytest.raises(tr.PoseFileError, match="median .* apart|frame numbers"):
        tr.import_poses(tmp_path / "vidG.txt", tmp_path / "clips", cfg=CurateConfig(traj_clip_seconds=CLIP_S,
                                                                                     gap_max_s=10.0))
    assert not (tmp_path / "clips" / "vidG_0000" / TRAJ_DATA).exists()


@pytest.mark.parametrize("name,text,match", [
    ("a.txt", "0 0 0 0 0 0 0 1\n0.2 0 0 0 0 0 1\n", r"a\.txt: line 2: expected 8 fields"),
    ("b.txt", "0 0 0 0 0 0 0 1\n0.2 0 0 zero 0 0 0 1\n", r"b\.txt: line 2: field 'z': 'zero' is not a number"),
    ("c.txt", "0 0 0 0 0 0 0 1\n# comment\n0 0 0 0 0 0 0 1\n", r"c\.txt: line 3: field 't': 0 does not increase"),
    ("d.txt", "0 0 inf 0 0 0 0 1\n", r"d\.txt: line 1: field 'y' is infinite"),
    ("e.txt", "nan 0 0 0 0 0 0 1\n", r"e\.txt: line 1: field 't' is NaN"),
    ("f.csv", "t,x,y,z,qx,qy,qw\n0,0,0,0,0,0,1\n", r"f\.csv: line 1: header has no qz column"),
    ("g.csv", "t,frame,x,y,z,qx,qy,qz,qw\n", r"g\.csv: line 1: expected exactly one stamp column"),
    ("h.csv", "t,x,y,z,qx,qy,qz,qw,valid\n0,0,0,0,0,0,0,1,maybe\n", r"h\.csv: line 2: field 'valid'"),
    ("images.txt", "1 1 0 0 0 0 0 0 1 f_0001.jpg\n\n2 1 0 0 0 0 0 0 1 f_0001.jpg\n\n",
     r"images\.txt: line 3: field 'NAME': frame 1 already on line 1"),
    ("images.txt", "1 1 0 0 0 0 0 0 1 f_0001.jpg\n2 1 0 0 0 0 0 0 1 f_0002.jpg\n",
     r"images\.txt: line 2: expected the POINTS2D line"),
])
def test_bad_pose_files_are_one_line_errors_naming_file_line_and_field(tmp_path, name, text, match):
    (tmp_path / name).write_text(text)
    with pytest.raises(tr.PoseFileError, match=match) as e:
        tr.load_poses(tmp_path / name, clock=tr.FrameClock("seconds", 30.0))
    assert "\n" not in str(e.value)


def test_cli_writes_clips_and_rejects_bad_input_before_writing(tmp_path, capsys):
    make_clips(tmp_path / "clips", "vidH", 2)
    make_clips(tmp_path / "clips", "vidI", 1)
    t = np.arange(0, 2 * CLIP_S * 5) / 5.0
    write_tum(tmp_path / "vidH.txt", t * 30 / 6, walk(t))  # DPVO-style stamps: stream index at 5 Hz
    (tmp_path / "vidI.txt").write_text("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0\n")
    args = ["--clips", str(tmp_path / "clips"), "--time-unit", "frames", "--fps", "30", "--frame-step", "6",
            f"curate.traj_clip_seconds={CLIP_S}"]  # an override among the pose files
    with pytest.raises(tr.PoseFileError, match="vidI.txt: line 2"):
        tr.main([str(tmp_path / "vidH.txt"), str(tmp_path / "vidI.txt"), *args])
    assert not (tmp_path / "clips" / "vidH_0000" / TRAJ_DATA).exists()  # nothing written
    assert tr.main([str(tmp_path / "vidH.txt"), *args]) == 0
    assert "2 clips written" in capsys.readouterr().out
    table = read_back(tmp_path / "clips" / "vidH_0001" / TRAJ_DATA)
    assert_matches(table, expected_clip(walk(t), 60, 1))
    assert tr.main([str(tmp_path / "vidH.txt"), *args, "--skip-existing"]) == 0
    assert "0 clips written, 2 kept" in capsys.readouterr().out
    with pytest.raises(tr.ConfigError, match="only curate"):
        tr.main([str(tmp_path / "vidH.txt"), *args, "--set", "train.steps=3"])  # the old flag, too


def test_a_pose_file_that_fails_its_clip_check_stops_the_command_before_any_clip_changes(tmp_path):
    # the second file parses, but holds poses of no clip of its video (frame numbers read as seconds)
    make_clips(tmp_path / "clips", "vidJ", 2)
    make_clips(tmp_path / "clips", "vidK", 1)
    t = np.arange(0, 2 * CLIP_S * 5) / 5.0
    write_tum(tmp_path / "vidJ.txt", t, walk(t))
    for c in ("vidJ_0000", "vidJ_0001"):  # an earlier import's clips
        (tmp_path / "clips" / c / TRAJ_DATA).write_text("earlier\n")
    tk = np.arange(0, 3000, 6.0)
    write_tum(tmp_path / "vidK.txt", tk, walk(tk / 30))
    args = ["--clips", str(tmp_path / "clips"), "--set", f"curate.traj_clip_seconds={CLIP_S}"]
    with pytest.raises(tr.PoseFileError, match="vidK.txt") as e:
        tr.main([str(tmp_path / "vidJ.txt"), str(tmp_path / "vidK.txt"), *args])
    assert "\n" not in str(e.value)
    for c in ("vidJ_0000", "vidJ_0001"):
        assert (tmp_path / "clips" / c / TRAJ_DATA).read_text() == "earlier\n"
    assert not (tmp_path / "clips" / "vidK_0000" / TRAJ_DATA).exists()


def test_per_clip_pose_file_and_leading_nan_reference(tmp_path):
    make_clips(tmp_path / "clips", "vidJ", 3)
    t = np.arange(0.4, CLIP_S, 0.2)  # tracking starts 0.4 s into the clip
    poses = walk(t + 100)
    write_tum(tmp_path / "any_name.txt", t, poses)
    done = tr.import_poses(tmp_path / "any_name.txt", tmp_path / "clips", clip="vidJ_0002", cfg=CFG)
    assert [c.clip_id for c in done] == ["vidJ_0002"] and done[0].nan_rows == 2
    table = read_back(tmp_path / "clips" / "vidJ_0002" / TRAJ_DATA)
    assert np.isnan(table.poses[:2]).all()
    np.testing.assert_allclose(table.poses[2], [0, 0, 0, 0, 0, 0, 1], atol=1e-12)  # first valid row = origin
    m = poses_to_matrices(poses)
    assert_matches(type(table)(table.t[2:], table.poses[2:], table.lines[2:]), np.linalg.inv(m[0]) @ m)


def test_slerp_takes_the_short_arc():
    q0 = yaw_quat(np.array([0.0]))
    q1 = -yaw_quat(np.array([0.4]))  # the same rotation as +q, on the far side of the sphere
    mid = tr.slerp(q0, q1, np.array([0.5]))
    np.testing.assert_allclose(quat_to_matrix(mid[0]), quat_to_matrix(yaw_quat(0.2)), atol=1e-12)
    assert math.isclose(float(np.linalg.norm(mid)), 1.0)
