"""Build a small dataset in the official UrbanNav layout, with injectable faults.

Used by the reader/validator tests and by the end-to-end test (extract -> store -> train):

    fx = make_official_dataset(tmp_path, n_traj=4, n_frames=40, seed=0,
                               faults=("unparsable_row", ("missing_frame", 3)))
    fx.data_dir / fx.traj_ids[0] / "0000.jpg"       # frames drawn with OpenCV
    fx.split_files["train"]                         # pickled list of ids (official format)
    fx.text_split_files["train"]                    # the same ids, one a line
    fx.faults                                       # {traj_id: (fault, ...)}

Trajectories: ``n_frames`` frames at 1 FPS, ``n_frames * pose_stride`` 5 Hz poses of a walk on
the x-z ground plane (y up, camera looking along +z, first pose at the origin), labels at goal
frames in ``[n_frames // 4, n_frames)``. A fault name alone takes the next trajectory (in order)
that no other fault has taken; ``(fault, index)`` picks it (several faults may share one).
"""

from __future__ import annotations

import json
import pickle
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from urbannav_jax.official.layout import LABELS, TRAJ_DATA, Kind, frame_name

# fault -> (problem kind it must produce, file it is in); "nan_row" is not a fault (a warning).
FAULTS: Mapping[str, tuple[Kind, str]] = {
    "missing_folder": (Kind.MISSING_FOLDER, ""),
    "missing_traj_data": (Kind.MISSING_FILE, TRAJ_DATA),
    "missing_label": (Kind.MISSING_FILE, LABELS),
    "unparsable_row": (Kind.UNPARSABLE_ROW, TRAJ_DATA),  # line 3
    "wrong_column_count": (Kind.WRONG_COLUMN_COUNT, TRAJ_DATA),  # line 5
    "invalid_json": (Kind.INVALID_JSON, LABELS),
    "empty_labels": (Kind.EMPTY_LABELS, LABELS),
    "bad_label_entry": (Kind.BAD_LABEL_ENTRY, LABELS),  # first entry loses "distance"
    "goal_outside": (Kind.GOAL_OUTSIDE_POSES, LABELS),  # key n_frames + 3 (also outside frames)
    "goal_without_frame": (Kind.GOAL_OUTSIDE_FRAMES, LABELS),  # last frames deleted
    "missing_frame": (Kind.MISSING_FRAME, "0005.jpg"),
    "empty_image": (Kind.UNREADABLE_IMAGE, "0002.jpg"),
    "corrupt_image": (Kind.UNREADABLE_IMAGE, "0003.jpg"),
    "truncated_image": (Kind.UNREADABLE_IMAGE, "0004.jpg"),
    "nan_row": (Kind.NAN_TRUNCATED, TRAJ_DATA),  # warning: poses truncated, trajectory good
}

_LANDMARKS = ("cafe", "bookshop", "fountain", "bus shelter", "clock tower", "bakery",
              "statue", "church", "pharmacy", "red door")
_COLOURS = ("red", "blue", "green", "yellow", "white", "striped")
_RELATIONS = ("next to the crossing", "on the left", "on the right", "at the corner",
              "past the trees", "across the square")
_YT_ALPHABET = np.array(list("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-_"))


@dataclass(frozen=True)
class OfficialFixture:
    root: Path  # tmp root: data/ and splits/ below it
    data_dir: Path  # one folder per trajectory
    traj_ids: tuple[str, ...]  # all ids, split order (including faulty ones)
    faults: Mapping[str, tuple[str, ...]]  # traj_id -> faults injected into it
    split_files: Mapping[str, Path]  # split name -> pickle
    text_split_files: Mapping[str, Path]  # split name -> text, one id a line
    n_frames: int
    pose_stride: int

    @property
    def clean_ids(self) -> tuple[str, ...]:
        """Ids that must validate as good (a NaN row alone keeps a trajectory good)."""
        return tuple(t for t in self.traj_ids if set(self.faults.get(t, ())) <= {"nan_row"})


def make_official_dataset(root: str | Path, n_traj: int = 4, n_frames: int = 40, seed: int = 0,
                          faults: Sequence[str | tuple[str, int]] = (), *,
                          image_size: tuple[int, int] = (72, 128), pose_stride: int = 5,
                          clips_per_video: int = 2,
                          split_sizes: Mapping[str, int] | None = None) -> OfficialFixture:
    """Write ``n_traj`` trajectories under ``root/data`` and split files under ``root/splits``.

    ``image_size`` (h, w): the real frames are 360x640; small ones keep tests fast.
    ``split_sizes``: ids per split in order (default: all in "train"); must sum to ``n_traj``.
    """
    if n_frames < 8:
        raise ValueError(f"n_frames: need >= 8 to place faults, got {n_frames}")
    root = Path(root)
    data_dir = root / "data"
    data_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)

    n_videos = -(-n_traj // clips_per_video)
    videos = ["".join(rng.choice(_YT_ALPHABET, 11)) for _ in range(n_videos)]
    traj_ids = tuple(f"{videos[i // clips_per_video]}_{i % clips_per_video:04d}"
                     for i in range(n_traj))
    for i, traj_id in enumerate(traj_ids):
        _write_trajectory(data_dir / traj_id, n_frames, pose_stride, image_size,
                          np.random.default_rng([seed, i]))

    assigned = _assign_faults(faults, n_traj)
    injected: dict[str, tuple[str, ...]] = {}
    for index, names in assigned.items():
        traj_id = traj_ids[index]
        for name in names:
            _inject(name, data_dir / traj_id, n_frames, pose_stride, np.random.default_rng([seed, index, 7]))
        injected[traj_id] = tuple(names)

    sizes = dict(split_sizes) if split_sizes is not None else {"train": n_traj}
    if sum(sizes.values()) != n_traj:
        raise ValueError(f"split_sizes: sizes {sizes} must sum to n_traj={n_traj}")
    split_files, text_split_files = {}, {}
    (root / "splits").mkdir(exist_ok=True)
    start = 0
    for name, size in sizes.items():
        ids = list(traj_ids[start:start + size])
        start += size
        split_files[name] = root / "splits" / f"{name}.pkl"
        split_files[name].write_bytes(pickle.dumps(ids, protocol=4))
        text_split_files[name] = root / "splits" / f"{name}.txt"
        text_split_files[name].write_text("".join(f"{t}\n" for t in ids))
    return OfficialFixture(root, data_dir, traj_ids, injected, split_files, text_split_files,
                           n_frames, pose_stride)


def _assign_faults(faults: Sequence[str | tuple[str, int]], n_traj: int) -> dict[int, list[str]]:
    assigned: dict[int, list[str]] = {}
    explicit = {f[1] for f in faults if not isinstance(f, str)}
    free = (i for i in range(n_traj) if i not in explicit)
    for fault in faults:
        name, index = (fault, None) if isinstance(fault, str) else fault
        if name not in FAULTS:
            raise ValueError(f"faults: unknown fault {name!r}; known: {sorted(FAULTS)}")
        if index is None:
            index = next(free, None)
            if index is None:
                raise ValueError(f"faults: more faults than the {n_traj} trajectories")
        if not 0 <= index < n_traj:
            raise ValueError(f"faults: trajectory index {index} outside 0..{n_traj - 1}")
        assigned.setdefault(index, []).append(name)
    return assigned


# --------------------------------------------------------------------------- a clean trajectory


def _write_trajectory(directory: Path, n_frames: int, pose_stride: int,
                      image_size: tuple[int, int], rng: np.random.Generator) -> None:
    directory.mkdir(parents=True)
    poses = _walk(n_frames * pose_stride, pose_stride, rng)
    t = np.arange(len(poses)) / pose_stride
    rows = (" ".join(f"{v:.9g}" for v in (ti, *p)) for ti, p in zip(t, poses))
    (directory / TRAJ_DATA).write_text("\n".join(rows) + "\n")

    h, w = image_size
    scene = rng.integers(40, 220, size=(6, 3))
    for k in range(n_frames):
        cv2.imwrite(str(directory / frame_name(k)), _draw_frame(k, h, w, scene),
                    [cv2.IMWRITE_JPEG_QUALITY, 90])

    keys = rng.choice(np.arange(n_frames // 4, n_frames), size=max(2, n_frames // 5), replace=False)
    labels = {}
    for t_g in sorted(int(k) for k in keys):
        labels[f"{t_g:04d}"] = [_label_entry(rng, h, w) for _ in range(rng.integers(1, 4))]
    (directory / LABELS).write_text(json.dumps(labels, indent=1))


def _walk(n_rows: int, pose_stride: int, rng: np.random.Generator) -> np.ndarray:
    """(n_rows, 7) x y z qx qy qz qw at 5 Hz: forward along the heading, yaw about +y."""
    dt = 1.0 / pose_stride
    speed = rng.uniform(1.0, 1.6)
    yaw = np.concatenate([[0.0], np.cumsum(rng.normal(0.0, 0.03, n_rows - 1))])
    step = speed * dt * np.stack([np.sin(yaw), np.zeros_like(yaw), np.cos(yaw)], axis=1)
    position = np.concatenate([np.zeros((1, 3)), np.cumsum(step[:-1], axis=0)])
    position[1:, 1] += rng.normal(0.0, 0.01, n_rows - 1)  # camera bob
    quat = np.stack([np.zeros_like(yaw), np.sin(yaw / 2), np.zeros_like(yaw), np.cos(yaw / 2)], 1)
    return np.concatenate([position, quat], axis=1)


def _draw_frame(k: int, h: int, w: int, scene: np.ndarray) -> np.ndarray:
    image = np.empty((h, w, 3), np.uint8)
    image[: h // 2] = np.linspace(230, 150, h // 2, dtype=np.uint8)[:, None, None]  # sky
    image[h // 2:] = 90  # street
    for j, colour in enumerate(scene):  # facades sliding past as the walker moves
        x = int((j * w / 3 - 4 * k) % (2 * w)) - w // 2
        cv2.rectangle(image, (x, h // 5), (x + w // 4, h // 2 + h // 8), colour.tolist(), -1)
    cv2.putText(image, f"{k:04d}", (2, h - 4), cv2.FONT_HERSHEY_SIMPLEX, h / 160, (255, 255, 255), 1)
    return image


def _label_entry(rng: np.random.Generator, h: int, w: int) -> dict[str, object]:
    x1, x2 = sorted(int(v) for v in rng.integers(0, w, 2))
    y1, y2 = sorted(int(v) for v in rng.integers(0, h, 2))
    prompt = (f"walk to the {rng.choice(_COLOURS)} {rng.choice(_LANDMARKS)} "
              f"{rng.choice(_RELATIONS)}")
    distance = round(float(rng.choice([rng.uniform(0.5, 5.0), rng.uniform(5.0, 40.0)])), 2)
    return {"prompt": prompt, "bbox": [x1, y1, x2, y2], "distance": distance}


# --------------------------------------------------------------------------- faults


def _replace_line(path: Path, line_no: int, text: str) -> None:
    lines = path.read_text().splitlines()
    lines[line_no - 1] = text
    path.write_text("\n".join(lines) + "\n")


def _inject(name: str, directory: Path, n_frames: int, pose_stride: int,
            rng: np.random.Generator) -> None:
    poses, labels = directory / TRAJ_DATA, directory / LABELS
    if name == "missing_folder":
        shutil.rmtree(directory)
    elif name == "missing_traj_data":
        poses.unlink()
    elif name == "missing_label":
        labels.unlink()
    elif name == "unparsable_row":
        _replace_line(poses, 3, "0.4 0.1 0.0 abc 0 0 0 1")
    elif name == "wrong_column_count":
        _replace_line(poses, 5, " ".join(poses.read_text().splitlines()[4].split()[:-1]))
    elif name == "invalid_json":
        labels.write_text('{"0012": [{"prompt": "walk to the cafe", "bbox": [1, 2, 3')
    elif name == "empty_labels":
        labels.write_text("{}")
    elif name == "bad_label_entry":
        data = json.loads(labels.read_text())
        del data[next(iter(data))][0]["distance"]
        labels.write_text(json.dumps(data))
    elif name == "goal_outside":
        data = json.loads(labels.read_text())
        data[f"{n_frames + 3:04d}"] = [{"prompt": "walk to the far tower",
                                                 "bbox": [0, 0, 4, 4], "distance": 3.0}]
        labels.write_text(json.dumps(data))
    elif name == "goal_without_frame":
        last_goal = max(int(k) for k in json.loads(labels.read_text()))
        for k in range(last_goal, n_frames):
            (directory / frame_name(k)).unlink()
    elif name == "missing_frame":
        (directory / frame_name(5)).unlink()
    elif name == "empty_image":
        (directory / frame_name(2)).write_bytes(b"")
    elif name == "corrupt_image":
        (directory / frame_name(3)).write_bytes(rng.bytes(2000))
    elif name == "truncated_image":
        path = directory / frame_name(4)
        path.write_bytes(path.read_bytes()[: int(path.stat().st_size * 0.6)])
    elif name == "nan_row":
        # NaN on the 1 Hz grid at 3/4 of the clip: 1 Hz poses truncate to 3 * n_frames // 4.
        row = pose_stride * (3 * n_frames // 4)
        lines = poses.read_text().splitlines()
        for r in (row, row + 2):
            t = lines[r].split()[0]
            lines[r] = " ".join([t] + ["nan"] * 7)
        poses.write_text("\n".join(lines) + "\n")
    else:  # pragma: no cover - _assign_faults checks names
        raise ValueError(name)
