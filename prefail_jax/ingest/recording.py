"""A realistic test recording made from the simulator: what a real cell would log, with its flaws.

``write_test_recording(data, out, RecordingConfig())`` renders simulated episodes of a dataset (a red
object on a blue carrier, the paper's set-up, so colour segmentation works too) and writes them in the
three formats the readers take:

- ``out/folder/<episode>/``: ``top.mp4``, ``side.mp4`` (lossy MPEG-4), ``top_stamps.csv``,
  ``side_stamps.csv``, ``robot.csv`` (RTDE columns at ``joint_rate_hz`` with clock jitter),
  ``top_masks.mp4``, ``side_masks.mp4`` (grey levels 0 / 100 / 200, boundaries perturbed), and
  ``out/folder/annotations.json``;
- ``out/bags/<episode>/``: a ROS 2 bag directory (MCAP storage) with JPEG ``CompressedImage`` topics per camera,
  mono8 mask topics and ``JointState`` at ``joint_rate_hz``; ``out/bags/annotations.json``;
- ``out/lerobot/``: a LeRobot v3 directory (Parquet tables, one MP4 per camera with every episode,
  mask videos as ``<key>_mask``) and ``annotations.json``.

Flaws: Gaussian sensor noise on the images, the side camera ``camera_offset_s`` behind the top one,
joint states at 125 Hz with jittered stamps, masks whose boundary is eroded or dilated by a pixel at
random per frame. The annotations are the dataset's t_stop and t_fail, in seconds.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from prefail_jax.ingest.align import resample
from prefail_jax.ingest.readers import BagTopics, LeRobotKeys, encode_masks
from prefail_jax.perception.features import render_trajectories
from prefail_jax.sim.config import SimConfig
from prefail_jax.sim.motion import nominal_reference

RED, BLUE = (0.85, 0.08, 0.08), (0.1, 0.2, 0.85)


@dataclasses.dataclass(frozen=True)
class RecordingConfig:
    size: int = 256  # camera resolution (square, pixels; at 64 the side view's carrier is a 1-2 px sliver)
    noise: float = 3.0  # sensor noise, grey levels (std)
    camera_offset_s: float = 0.004  # the side camera's delay behind the top camera
    joint_rate_hz: float = 125.0
    jitter_s: float = 0.0004  # std of the joint states' clock jitter
    clock_start_s: float = 1.0  # the recording clock at the first frame (ROS takes a zero stamp as unset)
    seed: int = 0


def rendered_episodes(data, traj: np.ndarray, cfg: RecordingConfig) -> dict:
    """Images and masks (B, T, 2, S, S[, 3]) of trajectories ``traj``, padded to the longest."""
    sim_cfg = SimConfig.from_dict(data.manifest["sim"])
    t_max = int(data.trajectories["length"][traj].max())
    frames = data.padded_frames(traj, t_max)
    scn = jax.tree.map(lambda x: np.asarray(x)[traj], data.require_scenario("a test recording"))
    scn = scn.replace(object_rgb=np.broadcast_to(np.float32(RED), (traj.size, 3)),
                      panel_rgb=np.broadcast_to(np.float32(BLUE), (traj.size, 3)))
    poses = [jnp.asarray(np.asarray(data.frames[k])[frames])
             for k in ("object_pos", "object_quat", "carrier_pos", "carrier_quat")]
    rgb, mask = render_trajectories(sim_cfg, scn, *poses, cfg.size)
    return {"rgb": np.asarray(rgb), "mask": np.asarray(mask).astype(np.uint8), "scenario": scn, "sim": sim_cfg}


def perturb_masks(masks: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Each frame's labels eroded, kept or dilated by one pixel at random (object and carrier apart)."""
    out = np.zeros_like(masks)
    kernel = np.ones((3, 3), np.uint8)
    for t, m in enumerate(masks):
        for label in (1, 2):
            body = (m == label).astype(np.uint8)
            op = rng.integers(3)
            body = cv2.erode(body, kernel) if op == 0 else cv2.dilate(body, kernel) if op == 2 else body
            if not body.any():
                body = (m == label).astype(np.uint8)
            out[t][body > 0] = label
    return out


def write_video(path: Path, frames: np.ndarray, fps: float) -> None:
    """(T, H, W, 3) RGB or (T, H, W) grey uint8 frames as an MPEG-4 video (lossy)."""
    h, w = frames.shape[1:3]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
        raise RuntimeError(f"{path}: OpenCV cannot write MPEG-4 video here")
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR) if f.ndim == 2 else cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()


_reference = jax.jit(nominal_reference)


def episode_streams(data, i: int, k: int, rendered: dict, cfg: RecordingConfig, rng) -> dict:
    """Everything one episode records: camera stamps, noisy images, perturbed masks, arm log."""
    n = int(data.trajectories["length"][i])
    fps = float(data.manifest["sim"]["physics"]["frame_rate_hz"])
    lo = int(data.offsets[i])
    t_top = cfg.clock_start_s + np.arange(n) / fps
    stamps = {"top": t_top, "side": t_top + cfg.camera_offset_s}
    images, masks = {}, {}
    for c, cam in enumerate(("top", "side")):
        clean = rendered["rgb"][k, :n, c].astype(np.float32)
        images[cam] = np.clip(clean + rng.normal(0, cfg.noise, clean.shape), 0, 255).astype(np.uint8)
        masks[cam] = perturb_masks(rendered["mask"][k, :n, c], rng)
    t_end = t_top[-1] + 1.2  # the arm log runs on past the last frame, as a real one does
    jt = np.arange(cfg.clock_start_s - 0.02, t_end, 1.0 / cfg.joint_rate_hz)
    jt = np.sort(jt + rng.normal(0, cfg.jitter_s, jt.shape))
    frame_t = np.asarray(data.frames["time"][lo:lo + n], np.float64) + cfg.clock_start_s
    scn = jax.tree.map(lambda x: x[k:k + 1], rendered["scenario"])
    # the plan at the log's stamps, padded to a multiple of 256 stamps so that one compiled function serves
    t_plan = jt - cfg.clock_start_s + float(data.frames["time"][lo])
    t_plan = np.pad(t_plan, (0, -t_plan.size % 256), mode="edge")
    _, target = _reference(jax.tree.map(lambda x: jnp.asarray(x)[0], scn), jnp.asarray(t_plan, jnp.float32))
    target = np.asarray(target)[:jt.size]
    arm = {"timestamp": jt, **{key: resample(jt, frame_t, np.asarray(data.frames[name][lo:lo + n]))
                               for key, name in (("q", "joint_pos"), ("qd", "joint_vel"), ("tcp", "ee_pos"))},
           "target_qd": np.asarray(target, np.float64)}
    knots = int(data.trajectories["t_stop"][i]), int(data.trajectories["t_fail"][i])
    return {"stamps": stamps, "images": images, "masks": masks, "arm": arm, "knots": knots, "fps": fps}


def annotation(ep: dict, step_time: np.ndarray) -> dict:
    """The episode's annotation in seconds on a time line of its steps (the dataset's t_stop, t_fail)."""
    t_stop, t_fail = ep["knots"]
    if t_fail < 0:
        return {"t0": float(step_time[0]), "outcome": "success"}
    return {"t0": float(step_time[0]), "t_stop": float(step_time[t_stop]) if t_stop >= 0 else None,
            "t_fail": float(step_time[t_fail])}


def write_folder_episode(folder: Path, ep: dict) -> None:
    folder.mkdir(parents=True)
    for cam in ("top", "side"):
        write_video(folder / f"{cam}.mp4", ep["images"][cam], ep["fps"])
        write_video(folder / f"{cam}_masks.mp4", encode_masks(ep["masks"][cam]), ep["fps"])
        np.savetxt(folder / f"{cam}_stamps.csv", ep["stamps"][cam], fmt="%.9f", header="timestamp", comments="")
    arm = ep["arm"]
    cols = {"timestamp": arm["timestamp"][:, None], "actual_q": arm["q"], "actual_qd": arm["qd"],
            "actual_TCP_pose": np.concatenate([arm["tcp"], np.zeros_like(arm["tcp"])], 1),
            "target_qd": arm["target_qd"]}
    header = " ".join(k if v.shape[1] == 1 else " ".join(f"{k}_{j}" for j in range(v.shape[1])) for k, v in cols.items())
    np.savetxt(folder / "robot.csv", np.concatenate(list(cols.values()), 1), fmt="%.7f", header=header, comments="")


TEST_TOPICS = BagTopics(top_mask="/camera_top/mask", side_mask="/camera_side/mask")
"""The topics of the test recording's bags: the default camera and joint topics plus mono8 masks."""


BAG_STORAGES = ("mcap", "sqlite3", "ros1")


def write_bag(path: Path, ep: dict, topics: BagTopics = TEST_TOPICS, storage: str = "mcap") -> None:
    """One episode as a ROS 2 bag directory (``mcap`` or ``sqlite3`` storage) or a ROS 1 ``.bag`` file
    (``ros1``), through rosbags' writers."""
    from rosbags.typesys import Stores, get_typestore

    if storage not in BAG_STORAGES:
        raise ValueError(f"storage: unknown {storage!r}; choose from {BAG_STORAGES}")
    ts = get_typestore(Stores.ROS1_NOETIC if storage == "ros1" else Stores.ROS2_HUMBLE)
    messages = sorted(_bag_messages(ep, topics, ts), key=lambda m: m[0])
    if storage == "ros1":
        from rosbags.rosbag1 import Writer as Ros1Writer
        writer, serialize = Ros1Writer(path), ts.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer, serialize = Writer(path, version=9, storage_plugin=plugin), ts.serialize_cdr
    with writer:
        conns = {}
        for t, (topic, msgtype), msg in messages:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
            writer.write(conns[topic], int(round(t * 1e9)), serialize(msg, msgtype))


def _bag_messages(ep: dict, topics: BagTopics, ts):
    """(time, (topic, msgtype), message) of every camera image (JPEG), mask (mono8) and joint state."""
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    Compressed, Image = ts.types["sensor_msgs/msg/CompressedImage"], ts.types["sensor_msgs/msg/Image"]
    Joint = ts.types["sensor_msgs/msg/JointState"]
    ros1 = "seq" in Header.__dataclass_fields__

    def header(t):
        stamp = Time(sec=int(t), nanosec=int(round((t - int(t)) * 1e9)))
        return Header(seq=0, stamp=stamp, frame_id="") if ros1 else Header(stamp=stamp, frame_id="")

    for cam in ("top", "side"):
        conn = (getattr(topics, cam), Compressed.__msgtype__)
        mconn = (getattr(topics, f"{cam}_mask"), Image.__msgtype__)
        for t, img, m in zip(ep["stamps"][cam], ep["images"][cam], ep["masks"][cam]):
            jpg = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])[1]
            yield t, conn, Compressed(header=header(t), format="jpeg", data=jpg.ravel())
            yield t, mconn, Image(header=header(t), height=m.shape[0], width=m.shape[1], encoding="mono8",
                                  is_bigendian=0, step=m.shape[1], data=m.ravel())
    arm = ep["arm"]
    for t, q, qd in zip(arm["timestamp"], arm["q"], arm["qd"]):
        yield t, (topics.joints, Joint.__msgtype__), Joint(header=header(t), name=list(topics.joint_names),
                                                           position=q, velocity=qd, effort=np.zeros(0))


def write_lerobot(root: Path, episodes: list[dict], keys: LeRobotKeys = LeRobotKeys()) -> None:
    """Episodes as a LeRobot v3 directory: one data and one episodes table, one video per camera (and
    mask) holding every episode back to back; the cameras share the top camera's stamps (LeRobot
    records synchronised frames) and the state is sampled at them."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    fps = episodes[0]["fps"]
    size = episodes[0]["images"]["top"].shape[1]
    videos = {k: root / "videos" / k / "chunk-000" / "file-000.mp4"
              for k in (keys.top, keys.side, keys.top + keys.mask_suffix, keys.side + keys.mask_suffix)}
    for p in videos.values():
        p.parent.mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    rows, meta, start = {"episode_index": [], "frame_index": [], "timestamp": [], keys.state: []}, [], 0
    for e, ep in enumerate(episodes):
        n = ep["images"]["top"].shape[0]
        t = np.arange(n) / fps
        arm = ep["arm"]
        q, qd = (resample(t + ep["stamps"]["top"][0], arm["timestamp"], arm[k]) for k in ("q", "qd"))
        rows["episode_index"] += [e] * n
        rows["frame_index"] += list(range(n))
        rows["timestamp"] += list(t)
        rows[keys.state] += [list(map(float, r)) for r in np.concatenate([q, qd], 1)]
        entry = {"episode_index": e, "length": n}
        for k in videos:
            entry.update({f"videos/{k}/chunk_index": 0, f"videos/{k}/file_index": 0,
                          f"videos/{k}/from_timestamp": start / fps, f"videos/{k}/to_timestamp": (start + n) / fps})
        meta.append(entry)
        start += n
    cat = lambda cam, what: np.concatenate([ep[what][cam] for ep in episodes])
    write_video(videos[keys.top], cat("top", "images"), fps)
    write_video(videos[keys.side], cat("side", "images"), fps)
    write_video(videos[keys.top + keys.mask_suffix], encode_masks(cat("top", "masks")), fps)
    write_video(videos[keys.side + keys.mask_suffix], encode_masks(cat("side", "masks")), fps)
    pq.write_table(pa.table(rows), root / "data" / "chunk-000" / "file-000.parquet")
    pq.write_table(pa.Table.from_pylist(meta), root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    video = {"dtype": "video", "shape": [size, size, 3], "names": ["height", "width", "channels"]}
    info = {"codebase_version": "v3.0", "robot_type": "ur5", "fps": fps, "total_episodes": len(episodes),
            "total_frames": start, "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "features": {**{k: video for k in videos}, keys.state: {"dtype": "float32", "shape": [12]},
                         "timestamp": {"dtype": "float32", "shape": [1]}}}
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    lerobot_ann = {f"episode_{e:06d}": annotation(ep, np.arange(ep["images"]["top"].shape[0]) / fps)
                   for e, ep in enumerate(episodes)}
    (root / "annotations.json").write_text(json.dumps(lerobot_ann, indent=2))


def write_test_recording(data, out: str | Path, traj=None, cfg: RecordingConfig = RecordingConfig(),
                         formats=("folder", "bags", "lerobot"), bag_storages=("mcap",)) -> Path:
    """Writes ``out/<format>/`` for trajectories ``traj`` (default: all) of a simulated dataset. Bags
    go to ``out/bags/`` in each of ``bag_storages``: ``mcap`` (there), ``sqlite3`` (``bags_sqlite3/``;
    both ROS 2 bag directories) or ``ros1`` (``bags_ros1/<episode>.bag``)."""
    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out} already exists; choose a new output directory")
    traj = np.arange(len(data)) if traj is None else np.asarray(traj)
    rng = np.random.default_rng(cfg.seed)
    rendered = rendered_episodes(data, traj, cfg)
    episodes = [episode_streams(data, int(i), k, rendered, cfg, rng) for k, i in enumerate(traj)]
    names = [f"episode_{int(i):04d}" for i in traj]
    # a step's time is the later stamp of its pair: the side camera's
    annotations = {n: annotation(ep, ep["stamps"]["side"]) for n, ep in zip(names, episodes)}
    if "folder" in formats:
        for name, ep in zip(names, episodes):
            write_folder_episode(out / "folder" / name, ep)
        (out / "folder" / "annotations.json").write_text(json.dumps(annotations, indent=2))
    for storage in bag_storages if "bags" in formats else ():
        folder = out / ("bags" if storage == "mcap" else f"bags_{storage}")
        folder.mkdir(parents=True)
        for name, ep in zip(names, episodes):
            write_bag(folder / (f"{name}.bag" if storage == "ros1" else name), ep, storage=storage)
        (folder / "annotations.json").write_text(json.dumps(annotations, indent=2))
    if "lerobot" in formats:
        write_lerobot(out / "lerobot", episodes)
    return out
