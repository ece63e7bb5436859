"""Real robot recordings in (issue 17): readers, alignment, annotations, bad recordings, and the round
trip simulation -> recording (MP4, MCAP, LeRobot) -> ingest -> dataset -> train.py."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from prefail_jax.perception.features import load_features
from prefail_jax.ingest import (Annotation, CameraStream, Episode, IngestConfig, JointStream, RecordingError,
                                SegmentConfig, ingest, parse_annotation, read_folder, read_lerobot, read_rosbag,
                                segment)
from prefail_jax.ingest.align import align, annotated_frames
from prefail_jax.ingest.recording import TEST_TOPICS, RecordingConfig, write_test_recording
from prefail_jax.labeling import DatasetConfig, LabelConfig, generate_dataset, load_dataset
from prefail_jax.labeling.dataset import DatasetError

TINY = DatasetConfig(num_trajectories=8, box_fraction=0.5, seed=3, shard_size=8, sim={"physics.horizon_s": 3.0})  # 4 failures
SPLIT = IngestConfig(split=(0.6, 0.2, 0.2))


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    from prefail_jax.perception.features import extract_features

    out = tmp_path_factory.mktemp("ingest") / "sim"
    generate_dataset(out, TINY, LabelConfig(), backend="native", progress=False)
    extract_features(out, images=False, progress=False)
    return load_dataset(out)


@pytest.fixture(scope="module")
def recording(simulated, tmp_path_factory):
    return write_test_recording(simulated, tmp_path_factory.mktemp("rec") / "rec", cfg=RecordingConfig(size=192),
                                bag_storages=("mcap", "sqlite3", "ros1"))


@pytest.fixture(scope="module")
def ingested(recording, tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    return {fmt: (out / fmt, ingest(episodes, out / fmt, SPLIT, progress=False))
            for fmt, episodes in (("folder", read_folder(recording / "folder")),
                                  ("bags", read_rosbag(sorted((recording / "bags").glob("episode_*")), TEST_TOPICS)),
                                  ("lerobot", read_lerobot(recording / "lerobot")))}


def test_each_reader_gives_the_recorded_frames_stamps_and_joint_states(simulated, recording):
    lengths = simulated.trajectories["length"]
    fps = simulated.manifest["sim"]["physics"]["frame_rate_hz"]
    folder = list(read_folder(recording / "folder"))
    bags = list(read_rosbag(sorted((recording / "bags").glob("episode_*")), TEST_TOPICS))
    lerobot = list(read_lerobot(recording / "lerobot"))
    for eps in (folder, bags, lerobot):
        assert [ep.top.images.shape[0] for ep in eps] == list(lengths)
        assert [ep.side.masks.shape[0] for ep in eps] == list(lengths)
        assert eps[0].top.images.shape[1:] == (192, 192, 3)
    for ep in folder + bags:  # the cameras: 30 Hz, the side one 4 ms behind; the arm at 125 Hz with jitter
        np.testing.assert_allclose(np.diff(ep.top.stamps), 1 / fps, atol=1e-6)
        np.testing.assert_allclose(ep.side.stamps - ep.top.stamps, 0.004, atol=1e-6)
        assert abs(np.median(np.diff(ep.joints.stamps)) - 1 / 125) < 2e-4
    np.testing.assert_allclose(lerobot[3].top.stamps, np.arange(lengths[3]) / fps, atol=1e-6)
    i = 2  # joint states resampled at the frames give the simulated joint angles back
    lo = simulated.offsets[i]
    t = folder[i].top.stamps + 0.004
    q = np.stack([np.interp(t, folder[i].joints.stamps, folder[i].joints.position[:, j]) for j in range(6)], 1)
    q_bag = np.stack([np.interp(t, bags[i].joints.stamps, bags[i].joints.position[:, j]) for j in range(6)], 1)
    sim_q = np.asarray(simulated.frames["joint_pos"][lo:lo + lengths[i]])
    assert np.abs(q - sim_q).max() < 0.02 and np.abs(q_bag - q).max() < 1e-6


def test_round_trip_gives_the_labels_and_features_within_tolerance(simulated, ingested):
    sim_f = load_features(simulated)
    for fmt, (path, summary) in ingested.items():
        data = load_dataset(path)
        assert not data.simulated and summary["episodes"] == len(simulated) and summary["dropped_frames"] == 0
        for k in ("t_stop", "t_fail", "failed", "length"):
            np.testing.assert_array_equal(data.trajectories[k], simulated.trajectories[k], err_msg=f"{fmt} {k}")
        np.testing.assert_allclose(data.frames["risk"], simulated.frames["risk"], atol=1e-6)
        np.testing.assert_array_equal(data.frames["label"], simulated.frames["label"])
        f = load_features(data)
        assert f["images"].shape == (data.num_frames, 2, 64, 64, 3)
        pose_err = np.median(np.abs(f["rel_pose"] - sim_f["rel_pose"]), 0)
        assert pose_err[:3].max() < 0.05, (fmt, pose_err)  # top camera: offsets and margin
        motion_err = np.median(np.abs(f["motion"] - sim_f["motion"]), 0)
        assert motion_err[0] < 0.5 and motion_err[1:3].max() < 1.0, (fmt, motion_err)  # top camera, README row 52
        # the RTDE log's TCP positions, or the flange by the UR5's kinematics where the log has none
        np.testing.assert_allclose(data.frames["ee_pos"], simulated.frames["ee_pos"], atol=0.02)
        if fmt == "folder":  # only the RTDE log holds the program's reference (target_qd): the plan
            assert np.median(np.abs(f["plan"] - sim_f["plan"])) < 0.01
        else:
            assert "plan" not in f
        bound = f["slip_bound"]  # running bounds: the lower one never falls, the upper one never rises
        assert bound.shape == (data.num_frames, 4) and np.all((bound[:, 2:] >= 0) & (bound[:, 2:] <= 1))
        for i in range(len(data)):
            lo, hi = data.offsets[i], data.offsets[i + 1]
            assert np.all(np.diff(bound[lo:hi, 0]) >= 0) and np.all(np.diff(bound[lo:hi, 1]) <= 0)
        assert summary["slip_share_median"] == pytest.approx(np.median(bound[data.offsets[1:] - 1, 3]))


def test_the_carrier_force_of_a_recording_is_the_plans(simulated, recording):
    """What ``slip_bound`` reads on a recording: the carrier's force from the RTDE log's joint angles and
    reference speeds (125 Hz, jittered stamps) at the frames equals the simulated set's plan force
    (``carrier_plan``'s horizon 0) within 0.015 g at the median (0.008 measured); from the measured speeds of
    a bag (the arm's actual motion, here the simulated frames') within 0.05 g (0.017)."""
    from prefail_jax.ingest.build import episode_carrier_force
    from prefail_jax.sim.config import SimConfig

    plan = load_features(simulated)["carrier_plan"][:, :3]
    folder = list(read_folder(recording / "folder"))
    bags = list(read_rosbag(sorted((recording / "bags").glob("episode_*")), TEST_TOPICS))
    for eps, tol in ((folder, 0.015), (bags, 0.05)):
        err = []
        for i, ep in enumerate(eps):
            al = align(ep)
            t0 = annotated_frames(ep.name, ep.annotation, al.time)[0]
            n = int(simulated.trajectories["length"][i])
            force = episode_carrier_force(ep, al.time[t0:t0 + n], SimConfig())
            err.append(np.linalg.norm(force - plan[simulated.offsets[i]:simulated.offsets[i + 1]], axis=1))
        assert np.median(np.concatenate(err)) < tol, (tol, np.median(np.concatenate(err)))


def test_train_and_evaluate_run_on_an_ingested_dataset(ingested, tmp_path):
    root = Path(__file__).resolve().parents[1]
    path, _ = ingested["folder"]
    out = subprocess.run([sys.executable, "train.py", "--dataset", str(path), "--run", str(tmp_path / "run"),
                          "--epochs", "1", "--no-progress", "--set", "train.steps_per_epoch=4",
                          "train.batch_size=16", "train.val_trajectories=4",
                          'model.inputs=["motion", "rel_pose", "rel_size", "plan", "slip_bound", "joint_vel"]'],
                         capture_output=True, text=True, cwd=root, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["split"] == "test" and metrics["evaluated"] == int((load_dataset(path).trajectories["split"] == 2).sum()) >= 2



def test_train_names_the_inputs_a_recording_lacks(ingested, tmp_path):
    root = Path(__file__).resolve().parents[1]
    path, _ = ingested["folder"]
    out = subprocess.run([sys.executable, "train.py", "--dataset", str(path), "--run", str(tmp_path / "run"),
                          "--epochs", "1", "--no-progress", "--set",
                          'model.inputs=["motion", "carrier_stop", "joint_vel"]'],
                         capture_output=True, text=True, cwd=root, timeout=600)
    assert out.returncode == 2, out.stderr[-2000:]
    assert "lack ['carrier_stop']" in out.stderr and 'model.inputs=["motion", "joint_vel"]' in out.stderr, out.stderr
    assert not (tmp_path / "run").exists()

def test_the_accelerator_default_trains_on_a_recording_without_the_seen_place(ingested):
    """A recording has no camera calibration: train.py's default goes on without the seen inputs, and where
    the recording lacks another of its inputs, the suggested list leaves both out."""
    import importlib.util

    from prefail_jax.model.config import RunConfig
    from prefail_jax.model.inputs import SCHEMA

    spec = importlib.util.spec_from_file_location("train_cli", Path(__file__).resolve().parents[1] / "train.py")
    train = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(train)
    cfg = RunConfig().with_overrides(train.DEFAULTS["accelerator"]["set"])
    path, _ = ingested["folder"]  # the RTDE log holds the plan
    data, features = train.ensure_dataset(path, "small", None, [], cfg.model.inputs, train.CELL_INPUTS)
    kept = train.without_cell_inputs(cfg, data, features).model.inputs
    assert set(kept) == set(cfg.model.inputs) - set(train.CELL_INPUTS)
    assert all(n in features for n in kept if SCHEMA[n].source == "features")
    with pytest.raises(DatasetError, match="seen_place"):  # asked for by name, they are refused by name
        train.ensure_dataset(path, "small", None, [], cfg.model.inputs)
    bags, _ = ingested["bags"]  # no plan in the bags
    with pytest.raises(DatasetError, match=r"lack \['plan'\]") as err:
        train.ensure_dataset(bags, "small", None, [], cfg.model.inputs, train.CELL_INPUTS)
    assert "seen_" not in str(err.value).split("model.inputs=")[1]


def test_colour_segmentation_finds_the_red_object_on_the_blue_carrier(recording):
    ep = next(read_folder(recording / "folder"))
    labels = segment(ep.top.images[:5])
    agree = np.mean(labels == ep.top.masks[:5])
    assert agree > 0.97, agree
    # the object is small (about 70 px); lossy chroma and the opening eat its rim, not its place
    assert (labels == 2).sum() > 0.6 * (ep.top.masks[:5] == 2).sum()
    for seg, mask in zip(labels, ep.top.masks[:5]):
        centre = lambda m: np.argwhere(m == 2).mean(0)
        assert np.abs(centre(seg) - centre(mask)).max() < 1.0
    with pytest.raises(ValueError, match="object_hsv"):
        SegmentConfig(object_hsv=(((0, 0, 0), (200, 255, 255)),))
    with pytest.raises(ValueError, match="ingest.reference"):
        IngestConfig(reference="corner")


def _episode(name="ep", n=20, side_shift=0.0, side_n=None, mask_shape=None, ann=Annotation(t0=0.0)):
    t = np.arange(n) / 30.0
    img = np.zeros((n, 32, 32, 3), np.uint8)
    masks = np.zeros((n, 32, 32), np.uint8)
    masks[:, 4:28, 4:28] = 1
    masks[:, 12:18, 12:18] = 2
    side_n = n if side_n is None else side_n
    side_masks = masks[:side_n] if mask_shape is None else np.zeros((side_n,) + mask_shape, np.uint8)
    jt = np.arange(-0.05, n / 30.0 + 0.05, 1 / 125)
    joints = JointStream(stamps=jt, position=np.zeros((jt.size, 6)), velocity=np.zeros((jt.size, 6)))
    return Episode(name=name, top=CameraStream(t, img, masks),
                   side=CameraStream(t[:side_n] + side_shift, img[:side_n], side_masks), joints=joints, annotation=ann)


@pytest.mark.parametrize("episode,message", [
    (_episode(side_n=12), "ep: camera side stops at 0.367 s, camera top at 0.633 s"),
    (_episode(mask_shape=(16, 16)), "ep: camera side masks are"),
    (_episode(ann=Annotation(t0=0.0, t_stop=0.3, t_fail=2.0)), "ep: annotation t_fail=2s lies outside the episode"),
])
def test_bad_recordings_are_refused_naming_the_episode_and_nothing_is_written(episode, message, tmp_path):
    with pytest.raises(RecordingError, match=message):
        ingest([_episode(name="fine"), episode], tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists() and list(tmp_path.iterdir()) == []


def test_non_monotone_stamps_missing_topics_and_annotations_are_refused(recording, tmp_path):
    ep = _episode()
    stamps = ep.top.stamps.copy()
    stamps[7] = stamps[5]
    bad = Episode(name="ep7", top=CameraStream(stamps, ep.top.images, ep.top.masks), side=ep.side, joints=ep.joints,
                  annotation=ep.annotation)
    with pytest.raises(RecordingError, match="ep7: camera top time stamps are not increasing at sample 7"):
        ingest([bad], tmp_path / "out", progress=False)
    topics = TEST_TOPICS.__class__(top="/no/such/topic", top_mask=TEST_TOPICS.top_mask, side_mask=TEST_TOPICS.side_mask)
    with pytest.raises(RecordingError, match=r"episode_0000: no topic \['/no/such/topic'\]"):
        next(read_rosbag(sorted((recording / "bags").glob("episode_*")), topics))
    copy = tmp_path / "folder"
    shutil.copytree(recording / "folder" / "episode_0000", copy / "episode_0000")
    with pytest.raises(RecordingError, match="episode_0000: no annotation"):
        next(read_folder(copy))
    assert not (tmp_path / "out").exists()


def test_annotations_are_checked_and_placed_on_the_step_time_line():
    with pytest.raises(RecordingError, match="x: annotation needs t0 <= t_stop < t_fail"):
        parse_annotation("x", {"t0": 0.5, "t_stop": 1.5, "t_fail": 1.0})
    with pytest.raises(RecordingError, match="x: a success has no t_stop"):
        parse_annotation("x", {"t0": 0.0, "outcome": "success", "t_stop": 1.0})
    assert parse_annotation("x", {"t0": "0.1", "t_stop": "", "t_fail": "1.0"}).t_stop is None  # CSV cells
    time = np.arange(30) / 30.0 + 10.0
    ann = Annotation(t0=10.1, t_stop=10.5, t_fail=10.8)
    assert annotated_frames("x", ann, time) == (3, 15, 24)  # t0, t_fail at or after; t_stop at or before
    assert annotated_frames("x", Annotation(t0=3, t_stop=10, t_fail=12, unit="frame"), time) == (3, 10, 12)


def test_alignment_pairs_unsynchronised_cameras_and_drops_lonely_frames():
    ep = _episode(n=30, side_shift=0.010)
    al = align(ep)
    assert al.dropped == 0 and np.allclose(al.gap, 0.010) and np.allclose(al.time, ep.side.stamps)
    with pytest.raises(RecordingError, match="ep: fewer than 2 camera frames pair within 5.0 ms"):
        align(ep, max_gap_s=0.005)  # every pair is 10 ms apart
    t = ep.side.stamps.copy()
    t[10] += 0.02  # one side frame 30 ms late: its top partner is dropped, the rest pair
    late = Episode(name="ep", top=ep.top, side=CameraStream(t, ep.side.images, ep.side.masks), joints=ep.joints,
                   annotation=ep.annotation)
    assert align(late).dropped == 1


def test_a_recording_dataset_refuses_what_needs_a_simulator(ingested):
    from prefail_jax.perception.features import extract_features

    path, _ = ingested["folder"]
    data = load_dataset(path)
    with pytest.raises(DatasetError, match="ingested from recordings"):
        data.require_scenario("the closed loop")
    with pytest.raises(DatasetError, match="extract_features"):
        extract_features(path, overwrite=True, progress=False)


def test_folds_cross_validate_an_ingested_dataset(ingested, tmp_path, capsys):
    import evaluate

    path, _ = ingested["folder"]
    rc = evaluate.main(["--folds", "3", "--dataset", str(path), "--epochs", "1", "--out", str(tmp_path / "cv"),
                        "--no-progress", "--set", "train.steps_per_epoch=2", "train.batch_size=16",
                        "train.val_trajectories=4", 'model.inputs=["motion", "rel_pose", "joint_vel", "past_risk"]'])
    assert rc == 0
    rows = json.loads((tmp_path / "cv" / "folds.json").read_text())
    data = load_dataset(path)
    assert sorted(rows) == ["fold 0", "fold 1", "fold 2"] and sum(r["n"] for r in rows.values()) == len(data)
    assert "mean +- std" in (tmp_path / "cv" / "folds.md").read_text()


def test_ingest_cli_exits_2_with_the_reason_and_writes_nothing(recording, tmp_path, capsys):
    from prefail_jax.ingest.__main__ import detect, main

    assert [detect(recording / f) for f in ("folder", "bags", "lerobot")] == ["folder", "rosbag", "lerobot"]
    (tmp_path / "empty").mkdir()
    assert main([str(tmp_path / "empty"), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    assert "no episode folders" in capsys.readouterr().err and not (tmp_path / "out").exists()
    assert main([str(recording / "bags"), "--out", str(tmp_path / "out"), "--top-topic", "/x", "--no-progress"]) == 2
    assert "no topic ['/x']" in capsys.readouterr().err and not (tmp_path / "out").exists()


@pytest.mark.parametrize("storage", ["sqlite3", "ros1"])
def test_sqlite_and_ros1_bags_read_like_mcap(recording, storage):
    paths = sorted((recording / f"bags_{storage}").glob("episode_*"))
    assert {p.suffix for p in paths} == ({".bag"} if storage == "ros1" else {""})
    got = list(read_rosbag(paths, TEST_TOPICS))
    mcap = list(read_rosbag(sorted((recording / "bags").glob("episode_*")), TEST_TOPICS))
    assert [e.name for e in got] == [e.name for e in mcap]
    for a, b in zip(got, mcap):
        for cam in ("top", "side"):
            np.testing.assert_array_equal(getattr(a, cam).images, getattr(b, cam).images)
            np.testing.assert_array_equal(getattr(a, cam).masks, getattr(b, cam).masks)
            np.testing.assert_allclose(getattr(a, cam).stamps, getattr(b, cam).stamps, atol=1e-9)
        np.testing.assert_allclose(a.joints.position, b.joints.position)
        np.testing.assert_allclose(a.joints.stamps, b.joints.stamps, atol=1e-9)


def test_image_folders_with_png_masks_read_like_the_videos(recording, tmp_path):
    import cv2

    video = next(read_folder(recording / "folder"))
    ep_dir = tmp_path / "folder" / "episode_0000"
    shutil.copytree(recording / "folder" / "episode_0000", ep_dir)
    shutil.copy(recording / "folder" / "annotations.json", tmp_path / "folder")
    for cam in ("top", "side"):
        stream = getattr(video, cam)
        (ep_dir / f"{cam}.mp4").unlink()
        (ep_dir / f"{cam}_masks.mp4").unlink()
        (ep_dir / cam).mkdir()
        (ep_dir / f"{cam}_masks").mkdir()
        if cam == "side":  # one binary mask per body instead of one label mask
            (ep_dir / f"{cam}_masks").rmdir()
            for body in ("carrier", "object"):
                (ep_dir / f"{cam}_{body}_masks").mkdir()
        for k, (img, mask) in enumerate(zip(stream.images, stream.masks)):
            cv2.imwrite(str(ep_dir / cam / f"{k:05d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            if cam == "top":
                cv2.imwrite(str(ep_dir / f"{cam}_masks" / f"{k:05d}.png"), mask)  # labels 0 / 1 / 2 as they are
            else:
                for body, label in (("carrier", 1), ("object", 2)):
                    cv2.imwrite(str(ep_dir / f"{cam}_{body}_masks" / f"{k:05d}.png"), (mask == label) * np.uint8(255))
    folder = next(read_folder(tmp_path / "folder"))
    for cam in ("top", "side"):
        np.testing.assert_array_equal(getattr(folder, cam).images, getattr(video, cam).images)
        np.testing.assert_array_equal(getattr(folder, cam).masks, getattr(video, cam).masks)
        np.testing.assert_allclose(getattr(folder, cam).stamps, getattr(video, cam).stamps)
