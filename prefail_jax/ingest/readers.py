"""Readers for what a robot cell records, each yielding ``Episode`` objects.

- ``read_folder``: one folder per episode: ``top.mp4`` and ``side.mp4`` (or image folders ``top/``,
  ``side/``), their time stamps, the UR RTDE recorder's CSV of the arm, masks optional (``FolderLayout``);
- ``read_lerobot``: a LeRobot v3 directory (``meta/info.json``, Parquet tables, one MP4 per camera and
  chunk holding many episodes) through ``pyarrow`` and OpenCV (``LeRobotKeys``);
- ``read_rosbag``: ROS 2 bags (MCAP or SQLite) and ROS 1 bags through ``rosbags`` (``BagTopics``), one
  episode per bag.

The optional extra ``pip install -e ".[real]"`` brings ``rosbags`` and ``pyarrow``. Masks hold labels
0 background, 1 carrier, 2 object: as those values, or as grey levels 0 / 100 / 200 (what survives a
lossy mask video); without masks, ``segment.SegmentConfig`` segments the images by colour.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from prefail_jax.ingest.annotations import annotation_for, load_annotations
from prefail_jax.ingest.episode import CameraStream, Episode, JointStream, RecordingError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")
CAMERAS = ("top", "side")


def decode_masks(raw: np.ndarray) -> np.ndarray:
    """(T, H, W) uint8 labels from masks stored as labels (max <= 2) or grey levels 0 / 100 / 200."""
    raw = np.asarray(raw)
    if raw.ndim == 4:
        raw = raw[..., 0]
    if raw.size and raw.max() <= 2:
        return raw.astype(np.uint8)
    return np.clip(np.rint(raw.astype(np.float32) / 100.0), 0, 2).astype(np.uint8)


def encode_masks(labels: np.ndarray) -> np.ndarray:
    """Labels -> grey levels 0 / 100 / 200 (uint8), the inverse of ``decode_masks`` for lossy videos."""
    return (np.asarray(labels, np.uint8) * 100).astype(np.uint8)


def read_video(path: Path, start: int = 0, count: int | None = None, grey: bool = False) -> tuple[np.ndarray, float]:
    """Frames ``start`` .. ``start + count`` of a video as (T, H, W, 3) RGB (or (T, H, W) grey) uint8, and
    its frame rate."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise RecordingError(f"{path}: OpenCV cannot open this video")
    fps = float(cap.get(cv2.CAP_PROP_FPS))
    if start:
        cap.set(cv2.CAP_PROP_POS_FRAMES, start)
    frames = []
    while count is None or len(frames) < count:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY if grey else cv2.COLOR_BGR2RGB))
    cap.release()
    if not frames:
        raise RecordingError(f"{path}: no frames from {start}")
    return np.stack(frames), fps


def read_images(folder: Path, grey: bool = False) -> np.ndarray:
    """Every image of a folder in name order, (T, H, W, 3) RGB or (T, H, W) unchanged (grey)."""
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise RecordingError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
    out = []
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED if grey else cv2.IMREAD_COLOR)
        if img is None:
            raise RecordingError(f"{f}: unreadable image")
        out.append(img if grey else cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    shapes = {o.shape for o in out}
    if len(shapes) > 1:
        raise RecordingError(f"{folder}: images of different sizes {sorted(shapes)}")
    return np.stack(out)


def read_csv_columns(path: Path) -> dict[str, np.ndarray]:
    """Numeric columns of a CSV with a header (UR's RTDE recorder writes space- or comma-separated)."""
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    if len(lines) < 2:
        raise RecordingError(f"{path}: no data rows")
    sep = next((d for d in ",;\t" if d in lines[0]), None)  # else whitespace, as RTDE's recorder writes
    rows = [[x for x in (ln.split(sep) if sep else ln.split())] for ln in lines]
    header = [h.strip() for h in rows[0]]
    try:
        values = np.array([[float(x) for x in r] for r in rows[1:]], np.float64)
    except ValueError as err:  # also rows of unequal length
        raise RecordingError(f"{path}: a row is not {len(rows[0])} numbers ({err})") from None
    if values.shape[1] != len(header):
        raise RecordingError(f"{path}: {values.shape[1]} values per row, {len(header)} column names")
    return {h: values[:, k] for k, h in enumerate(header)}


def vector(columns: dict[str, np.ndarray], prefix: str, n: int, where: str, required: bool = True):
    """(J, n) from columns ``prefix_0`` .. ``prefix_{n-1}`` (RTDE's naming), or None if absent."""
    names = [f"{prefix}_{k}" for k in range(n)]
    missing = [c for c in names if c not in columns]
    if missing:
        if required:
            raise RecordingError(f"{where}: no columns {missing[0]}..{missing[-1]} (have {sorted(columns)[:8]} ...)")
        return None
    return np.stack([columns[c] for c in names], 1)


@dataclasses.dataclass(frozen=True)
class FolderLayout:
    """Names inside one episode folder (``read_folder``); the defaults are UR RTDE's column names."""

    robot_csv: str = "robot.csv"
    time_column: str = "timestamp"
    q_prefix: str = "actual_q"
    qd_prefix: str = "actual_qd"
    tcp_prefix: str = "actual_TCP_pose"  # optional: its first 3 columns, the TCP position (m)
    plan_prefix: str = "target_qd"  # optional: the program's reference joint velocities
    stamps_suffix: str = "_stamps.csv"  # <camera>_stamps.csv: one column 'timestamp' (s); for videos optional
    masks_suffix: str = "_masks"  # <camera>_masks.mp4 or <camera>_masks/ (optional)


def _folder_camera(ep: Path, cam: str, layout: FolderLayout) -> CameraStream:
    video, folder = ep / f"{cam}.mp4", ep / cam
    if video.is_file():
        images, fps = read_video(video)
    elif folder.is_dir():
        images, fps = read_images(folder), None
    else:
        raise RecordingError(f"{ep.name}: no camera {cam} ({cam}.mp4 or {cam}/ with images)")
    stamps_file = ep / f"{cam}{layout.stamps_suffix}"
    if stamps_file.is_file():
        stamps = read_csv_columns(stamps_file).get("timestamp")
        if stamps is None:
            raise RecordingError(f"{stamps_file}: no 'timestamp' column")
    elif fps:
        stamps = np.arange(images.shape[0]) / fps
    else:
        raise RecordingError(f"{ep.name}: camera {cam} is an image folder without {stamps_file.name}")
    # frame, stamp and mask counts are checked with everything else by episode.check_episode
    return CameraStream(stamps=stamps, images=images, masks=_folder_masks(ep, cam, layout.masks_suffix))


def _read_mask_source(stem: Path) -> np.ndarray | None:
    """Grey masks from ``<stem>.mp4`` or the images of folder ``<stem>/``; None if neither exists."""
    if stem.with_name(stem.name + ".mp4").is_file():
        return read_video(stem.with_name(stem.name + ".mp4"), grey=True)[0]
    if stem.is_dir():
        return read_images(stem, grey=True)
    return None


def _folder_masks(ep: Path, cam: str, suffix: str) -> np.ndarray | None:
    """Label masks of one camera: ``<cam><suffix>`` (labels, or grey levels 0 / 100 / 200), or one binary
    mask per body, ``<cam>_carrier<suffix>`` and ``<cam>_object<suffix>`` (any non-zero pixel is the body;
    the object wins where both are set); None without masks."""
    labels = _read_mask_source(ep / f"{cam}{suffix}")
    if labels is not None:
        return decode_masks(labels)
    carrier, obj = (_read_mask_source(ep / f"{cam}_{body}{suffix}") for body in ("carrier", "object"))
    if carrier is None and obj is None:
        return None
    if carrier is None or obj is None or carrier.shape != obj.shape:
        raise RecordingError(f"{ep.name}: camera {cam} needs both {cam}_carrier{suffix} and {cam}_object{suffix} "
                             f"masks of one size")
    return np.where(obj > 127, 2, np.where(carrier > 127, 1, 0)).astype(np.uint8)


def folder_joints(path: Path, layout: FolderLayout, where: str) -> JointStream:
    """The arm's state from an RTDE-style CSV."""
    if not path.is_file():
        raise RecordingError(f"{where}: no robot state ({path.name})")
    cols = read_csv_columns(path)
    if layout.time_column not in cols:
        raise RecordingError(f"{where}: {path.name} has no {layout.time_column!r} column")
    tcp = vector(cols, layout.tcp_prefix, 6, where, required=False)
    return JointStream(stamps=cols[layout.time_column], position=vector(cols, layout.q_prefix, 6, where),
                       velocity=vector(cols, layout.qd_prefix, 6, where),
                       tcp=None if tcp is None else tcp[:, :3],
                       target_velocity=vector(cols, layout.plan_prefix, 6, where, required=False))


def read_folder(root: str | Path, layout: FolderLayout = FolderLayout()) -> Iterator[Episode]:
    """One ``Episode`` per sub-folder of ``root`` (sorted by name) that holds the robot CSV."""
    root = Path(root)
    table = load_annotations(root)
    folders = sorted(p for p in root.iterdir() if p.is_dir() and (p / layout.robot_csv).exists())
    if not folders:
        raise RecordingError(f"{root}: no episode folders (sub-folders with {layout.robot_csv})")
    for ep in folders:
        cams = {cam: _folder_camera(ep, cam, layout) for cam in CAMERAS}
        yield Episode(name=ep.name, top=cams["top"], side=cams["side"],
                      joints=folder_joints(ep / layout.robot_csv, layout, ep.name),
                      annotation=annotation_for(ep.name, table, ep))


@dataclasses.dataclass(frozen=True)
class LeRobotKeys:
    """Feature names of a LeRobot v3 dataset (``read_lerobot``)."""

    top: str = "observation.images.top"
    side: str = "observation.images.side"
    state: str = "observation.state"  # 12 values per frame: joint angles then joint speeds (or 6: angles)
    velocity: str | None = None  # a separate feature of joint speeds, if the state holds only angles
    plan: str | None = None  # a feature with the program's reference joint velocities, if recorded
    mask_suffix: str = "_mask"  # <camera key><suffix>: mask videos, if recorded


def read_lerobot(root: str | Path, keys: LeRobotKeys = LeRobotKeys()) -> Iterator[Episode]:
    """Episodes of a LeRobot v3 directory; episode names are ``episode_<index:06d>``."""
    import pyarrow.parquet as pq

    root = Path(root)
    info_file = root / "meta" / "info.json"
    if not info_file.is_file():
        raise RecordingError(f"{root}: no meta/info.json (not a LeRobot dataset)")
    info = json.loads(info_file.read_text())
    features = info.get("features", {})
    for key in (keys.top, keys.side, keys.state):
        if key not in features:
            raise RecordingError(f"{root}: no feature {key!r} (have {sorted(features)}); set LeRobotKeys")
    data = pq.read_table(sorted((root / "data").glob("*/*.parquet"))).to_pydict()
    episodes = pq.read_table(sorted((root / "meta" / "episodes").glob("*/*.parquet"))).to_pydict()
    fps, table = float(info["fps"]), load_annotations(root)
    ep_index = np.asarray(data["episode_index"])
    for row, index in enumerate(episodes["episode_index"]):
        name = f"episode_{int(index):06d}"
        rows = np.flatnonzero(ep_index == index)
        rows = rows[np.argsort(np.asarray(data["frame_index"])[rows])]
        stamps = np.asarray(data["timestamp"], np.float64)[rows]
        state = np.asarray([data[keys.state][r] for r in rows], np.float64)
        vel = (np.asarray([data[keys.velocity][r] for r in rows], np.float64) if keys.velocity
               else state[:, 6:12])
        plan = np.asarray([data[keys.plan][r] for r in rows], np.float64) if keys.plan else None
        if state.shape[1] < 6 or vel.shape[1] != 6:
            raise RecordingError(f"{name}: {keys.state} has {state.shape[1]} values; need 12 (angles, speeds) "
                                 f"or 6 with LeRobotKeys.velocity")
        cams = {}
        for cam, key in (("top", keys.top), ("side", keys.side)):
            cams[cam] = _lerobot_camera(root, info, episodes, row, key, keys.mask_suffix, features, fps, stamps, name)
        joints = JointStream(stamps=stamps, position=state[:, :6], velocity=vel, target_velocity=plan)
        yield Episode(name=name, top=cams["top"], side=cams["side"], joints=joints,
                      annotation=annotation_for(name, table))


def _lerobot_video(root, info, episodes, row, key, fps, count, name, grey=False):
    chunk = int(episodes[f"videos/{key}/chunk_index"][row])
    file = int(episodes[f"videos/{key}/file_index"][row])
    path = root / info["video_path"].format(video_key=key, chunk_index=chunk, file_index=file)
    start = int(round(float(episodes[f"videos/{key}/from_timestamp"][row]) * fps))
    frames, _ = read_video(path, start, count, grey)
    if frames.shape[0] < count:
        raise RecordingError(f"{name}: camera {key} has {frames.shape[0]} frames in {path.name}, the table {count}")
    return frames


def _lerobot_camera(root, info, episodes, row, key, mask_suffix, features, fps, stamps, name) -> CameraStream:
    images = _lerobot_video(root, info, episodes, row, key, fps, stamps.size, name)
    masks = None
    if key + mask_suffix in features:
        masks = decode_masks(_lerobot_video(root, info, episodes, row, key + mask_suffix, fps, stamps.size, name,
                                            grey=True))
    return CameraStream(stamps=stamps, images=images, masks=masks)


@dataclasses.dataclass(frozen=True)
class BagTopics:
    """Topics of a ROS bag (``read_rosbag``): ``sensor_msgs/Image`` or ``CompressedImage`` per camera,
    ``sensor_msgs/JointState`` for the arm, optional mask image topics (mono8 labels or grey levels)."""

    top: str = "/camera_top/image_raw/compressed"
    side: str = "/camera_side/image_raw/compressed"
    joints: str = "/joint_states"
    top_mask: str | None = None
    side_mask: str | None = None
    joint_names: tuple[str, ...] = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint",
                                    "wrist_2_joint", "wrist_3_joint")


def image_from_msg(msg, grey: bool = False) -> np.ndarray:
    """(H, W, 3) RGB (or (H, W) grey) uint8 of a ``sensor_msgs/Image`` or ``CompressedImage``."""
    if hasattr(msg, "format"):  # CompressedImage
        img = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise RecordingError(f"a compressed image ({msg.format}) does not decode")
        if grey:
            return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 else np.repeat(img[..., None], 3, -1)
    channels = {"rgb8": 3, "bgr8": 3, "mono8": 1}.get(msg.encoding)
    if channels is None:
        raise RecordingError(f"image encoding {msg.encoding!r}; rgb8, bgr8 and mono8 are read")
    img = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.step)[:, :msg.width * channels]
    img = img.reshape(msg.height, msg.width, channels)
    if grey:
        return img[..., 0]
    return img[..., ::-1] if msg.encoding == "bgr8" else np.repeat(img, 3, -1) if channels == 1 else img


def read_rosbag(paths, topics: BagTopics = BagTopics(), annotations: str | Path | None = None) -> Iterator[Episode]:
    """One ``Episode`` per bag (a ROS 2 bag directory or ``.mcap`` / ``.db3`` file, or a ROS 1 ``.bag``);
    header stamps when set, else the log time. Annotations from ``annotations`` (a folder with
    ``annotations.json`` / ``.csv``), default the folder above the first bag, keyed by the bag's stem."""
    from rosbags.highlevel import AnyReader

    paths = [Path(p) for p in ([paths] if isinstance(paths, (str, Path)) else paths)]
    table = load_annotations(Path(annotations) if annotations else paths[0].parent)
    for path in paths:
        name = path.stem
        with AnyReader([path]) as reader:
            streams = _bag_streams(reader, topics, name)
        cams = {}
        for cam in CAMERAS:
            stamps, images = streams[getattr(topics, cam)]
            masks = None
            mask_topic = getattr(topics, f"{cam}_mask")
            if mask_topic:  # as many masks as images: episode.check_episode
                masks = decode_masks(np.stack(streams[mask_topic][1]))
            cams[cam] = CameraStream(stamps=stamps, images=np.stack(images), masks=masks)
        j_stamps, (pos, vel) = streams[topics.joints]
        yield Episode(name=name, top=cams["top"], side=cams["side"],
                      joints=JointStream(stamps=j_stamps, position=pos, velocity=vel),
                      annotation=annotation_for(name, table))


def _bag_streams(reader, topics: BagTopics, name: str) -> dict:
    wanted = {t for t in (topics.top, topics.side, topics.joints, topics.top_mask, topics.side_mask) if t}
    present = {c.topic for c in reader.connections}
    missing = sorted(wanted - present)
    if missing:
        raise RecordingError(f"{name}: no topic {missing} in the bag (has {sorted(present)}); set BagTopics")
    grey = {topics.top_mask, topics.side_mask} - {None}
    out = {t: ([], []) for t in wanted}
    joints = ([], [], [])
    for conn, log_ns, raw in reader.messages(connections=[c for c in reader.connections if c.topic in wanted]):
        msg = reader.deserialize(raw, conn.msgtype)
        stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
        stamp = stamp if stamp > 0 else log_ns * 1e-9
        if conn.topic == topics.joints:
            order = [list(msg.name).index(j) for j in topics.joint_names] if list(msg.name) else list(range(6))
            joints[0].append(stamp)
            joints[1].append(np.asarray(msg.position)[order])
            joints[2].append(np.asarray(msg.velocity)[order] if len(msg.velocity) else np.full(6, np.nan))
        else:
            out[conn.topic][0].append(stamp)
            out[conn.topic][1].append(image_from_msg(msg, grey=conn.topic in grey))
    result = {t: (np.asarray(s, np.float64), imgs) for t, (s, imgs) in out.items() if t != topics.joints}
    result[topics.joints] = (np.asarray(joints[0], np.float64), (np.asarray(joints[1]), np.asarray(joints[2])))
    for topic, (stamps, _) in result.items():
        if stamps.size == 0:
            raise RecordingError(f"{name}: topic {topic} holds no messages")
    return result
