"""Datasets on disk: stratified splits, validation on load, atomic and resumable sharded runs."""

import dataclasses
import json
import shutil

import numpy as np
import pytest

from prefail_jax.labeling import (DatasetConfig, DatasetError, LabelConfig, generate_dataset,
                                  load_dataset, preset, stratified_split)
from prefail_jax.configkit import ConfigError
from prefail_jax.labeling import labeler as labeler_module
from prefail_jax.labeling.cli import main as label_cli
from prefail_jax.sim import Simulator

TINY = DatasetConfig(num_trajectories=12, box_fraction=0.25, seed=5, shard_size=6)


@pytest.fixture(scope="module")
def tiny_sim():
    return Simulator(TINY.sim_config(), "native")


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory, tiny_sim):
    out = tmp_path_factory.mktemp("data") / "tiny"
    data, stats = generate_dataset(out, TINY, LabelConfig(), sim=tiny_sim, progress=False)
    return data, stats


def test_stratified_split_spreads_every_stratum():
    rng = np.random.default_rng(0)
    failed = rng.random(1000) < 0.4
    family = rng.integers(0, 3, 1000)
    split = stratified_split(failed, family, (0.8, 0.1, 0.1), seed=1)
    for f in (False, True):
        for fam in range(3):
            stratum = (failed == f) & (family == fam)
            shares = np.bincount(split[stratum], minlength=3) / stratum.sum()
            np.testing.assert_allclose(shares, [0.8, 0.1, 0.1], atol=1.0 / stratum.sum() + 1e-9)
    assert not np.array_equal(split, stratified_split(failed, family, (0.8, 0.1, 0.1), seed=2))


def test_dataset_layout_and_manifest(tiny_dataset):
    data, stats = tiny_dataset
    m = data.manifest
    assert len(data) == m["counts"]["trajectories"] == 12 - m["counts"]["invalid_excluded"]
    assert m["counts"]["failures"] == int(data.trajectories["failed"].sum())
    assert m["estop_model"]["latency_s"] == TINY.sim_config().estop.latency_s
    assert m["backend"] == "native" and m["dataset"]["seed"] == 5 and "package_version" in m
    assert sum(m["counts"]["splits"].values()) == len(data)
    assert isinstance(data.frames["risk"], np.memmap)
    # Hard cut-off: a failed trajectory ends at t_fail with risk 1.
    for i in range(len(data)):
        tr = data.trajectory(i)
        assert tr["risk"].shape[0] == tr["length"]
        if tr["failed"]:
            assert tr["length"] == tr["t_fail"] + 1 and tr["risk"][-1] == 1.0
        else:
            assert np.all(tr["risk"] == 0) and tr["length"] == TINY.sim_config().physics.num_frames
    assert not (data.path.parent / "tiny.partial").exists()


def _copy(data, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(data.path, dst)
    return dst


def test_truncated_array_is_rejected(tiny_dataset, tmp_path):
    dst = _copy(tiny_dataset[0], tmp_path)
    f = dst / "frames" / "joint_pos.npy"
    f.write_bytes(f.read_bytes()[:-100])
    with pytest.raises(DatasetError, match="joint_pos"):
        load_dataset(dst)


def test_mismatched_manifest_missing_file_and_nan_are_rejected(tiny_dataset, tmp_path):
    dst = _copy(tiny_dataset[0], tmp_path)
    manifest = json.loads((dst / "manifest.json").read_text())
    manifest["arrays"]["frames/risk"]["shape"][0] += 1
    (dst / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="risk"):
        load_dataset(dst)
    manifest["arrays"]["frames/risk"]["shape"][0] -= 1
    manifest["schema_version"] = 99
    (dst / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="schema"):
        load_dataset(dst)
    manifest["schema_version"] = 1
    (dst / "manifest.json").write_text(json.dumps(manifest))
    risk = np.load(dst / "frames" / "risk.npy")
    risk[3] = np.nan
    np.save(dst / "frames" / "risk.npy", risk)
    with pytest.raises(DatasetError, match="non-finite"):
        load_dataset(dst)
    (dst / "frames" / "risk.npy").unlink()
    with pytest.raises(DatasetError, match="missing"):
        load_dataset(dst)
    with pytest.raises(DatasetError, match="manifest"):
        load_dataset(tmp_path / "nowhere")


def test_interrupted_run_resumes_without_redoing_shards(tiny_dataset, tiny_sim, tmp_path, monkeypatch):
    out = tmp_path / "resumed"
    real_label = labeler_module.Labeler.label
    calls = {"n": 0}

    def crash_on_second_shard(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt("simulated interruption")
        return real_label(self, *args, **kwargs)

    monkeypatch.setattr(labeler_module.Labeler, "label", crash_on_second_shard)
    with pytest.raises(KeyboardInterrupt):
        generate_dataset(out, TINY, LabelConfig(), sim=tiny_sim, progress=False)
    assert not out.exists()  # nothing that looks finished
    assert sorted(p.name for p in (tmp_path / "resumed.partial").iterdir()) == ["plan.json",
                                                                                 "shard_00000"]
    with pytest.raises(ValueError, match="different settings"):
        generate_dataset(out, TINY, LabelConfig(curve="linear"), sim=tiny_sim, progress=False)
    data, stats = generate_dataset(out, TINY, LabelConfig(), sim=tiny_sim, progress=False)
    assert stats["resumed_shards"] == 1 and calls["n"] == 3  # only shard 1 was labelled again
    reference = tiny_dataset[0]
    for group in ("frames", "trajectories"):
        for k, v in getattr(reference, group).items():
            np.testing.assert_array_equal(getattr(data, group)[k], v, err_msg=k)


def test_converged_preset_is_the_paper_preset_with_the_solver_converged_and_overrides_add_to_it():
    """``paper_converged`` samples the paper preset's scenarios (everything but the physics the same) with Newton
    caps 20 / 20; a ``sim`` override adds to a preset's own instead of replacing them."""
    converged = preset("paper_converged")
    assert dataclasses.replace(converged, sim={}) == preset("paper")
    physics = converged.sim_config().physics
    assert (physics.solver_iterations, physics.ls_iterations) == (20, 20)
    assert preset("paper").sim_config().physics.solver_iterations == 4
    longer = preset("paper_converged", sim={"physics.horizon_s": 4.0, "physics.ls_iterations": 10})
    assert dict(longer.sim) == {"physics.solver_iterations": 20, "physics.ls_iterations": 10,
                                "physics.horizon_s": 4.0}
    with pytest.raises(ConfigError, match="unknown 'paper_slow'"):
        preset("paper_slow")


def test_cli_rejects_bad_input(tmp_path, capsys):
    assert label_cli(["--out", str(tmp_path / "x"), "--n", "0"]) == 2
    assert "num_trajectories" in capsys.readouterr().err
    assert label_cli(["--out", str(tmp_path / "x"), "--set", "object.mass=[-1, 2]"]) == 2
    assert "object.mass" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_extracted_features_match_the_per_trajectory_computation(tiny_dataset, tmp_path):
    import jax.numpy as jnp

    from prefail_jax.perception.features import extract_features, load_features, scenario_contours
    from prefail_jax.perception.relative_motion import relative_motion, relative_size
    from prefail_jax.perception.slip import slip_bounds, threshold_px
    from prefail_jax.sim import SimConfig

    data, _ = tiny_dataset
    path = tmp_path / "tiny"
    shutil.copytree(data.path, path)
    extract_features(path, chunk=8, progress=False)  # 12 trajectories: a full chunk and a padded one
    data = load_dataset(path)
    features = load_features(data)
    assert {k: v.shape for k, v in load_features(path).items()} == {k: v.shape for k, v in features.items()}
    assert features["motion"].shape == (data.num_frames, 6)
    assert features["images"].shape == (data.num_frames, 2, 64, 64, 3) and features["images"].dtype == np.uint8
    cfg = SimConfig.from_dict(data.manifest["sim"])
    for i in (0, 5, 11):  # each trajectory alone, unpadded, equals its rows of the batched extraction
        tr = data.trajectory(i)
        scn = data.scenario.take(np.array([i]))
        poses = [jnp.asarray(np.asarray(tr[k])[None]) for k in
                 ("object_pos", "object_quat", "carrier_pos", "carrier_quat")]
        obj, car = scenario_contours(cfg, scn, *poses, 64, 64)
        own = np.asarray(relative_motion(obj, car))[0]
        rows = np.asarray(features["motion"][data.offsets[i]:data.offsets[i + 1]])
        np.testing.assert_allclose(rows, own, atol=0.01)  # measured <= 0.0024 px of up to 96 px
        assert np.all(rows[0] == 0.0)
        size = np.moveaxis(np.asarray(relative_size(obj, car))[0], 0, 1).reshape(-1, 6)  # (cam, T, 3) -> (T, 6)
        np.testing.assert_allclose(features["rel_size"][data.offsets[i]:data.offsets[i + 1]], size, rtol=1e-3)  # 4e-5 measured
        bound = features["slip_bound"][data.offsets[i]:data.offsets[i + 1]]  # from this trajectory's rows alone
        force = features["carrier_plan"][data.offsets[i]:data.offsets[i + 1], :3]
        np.testing.assert_array_equal(bound, np.asarray(slip_bounds(rows[None], force[None], threshold_px(64)))[0])
    # Both cameras place the object where the simulator has it (the triangulated outline centres).
    seen, true = np.asarray(features["seen_place"]), np.asarray(features["object_state"])
    err = np.linalg.norm(seen[:, 0:2] - true[:, 0:2], axis=1)  # in the panel's plane (m)
    # Measured 2.9 mm median, 8.9 mm at the 99th percentile: the outline's centre is not the body's origin
    # for every shape (wedges, hulls); margins within 0.08 of the half size.
    assert np.median(err) < 0.005 and np.percentile(err, 99) < 0.015, (np.median(err), np.percentile(err, 99))
    np.testing.assert_allclose(seen[:, 5:7], true[:, 6:8], atol=0.12)  # margins, fraction of the half size
    assert features["seen_slide"].shape == (data.num_frames, 8)
    from benchmarks.observable_gap import seen_inputs  # its backfill of older feature sets: the same arrays
    backfill = seen_inputs(data, features, chunk=8)
    for name in ("seen_place", "seen_slide", "seen_slide_range"):
        np.testing.assert_allclose(backfill[name], features[name], atol=1e-5)
    from benchmarks.observable_gap import MID_FRICTIONS, seen_from_place  # from the stored place: the same again
    from prefail_jax.perception.place import SEEN_FRICTIONS
    again = seen_from_place(data, features["seen_place"], {**SEEN_FRICTIONS, **MID_FRICTIONS}, chunk=8)
    for name in SEEN_FRICTIONS:
        np.testing.assert_allclose(again[name], features[name], atol=1e-5)
    mid = again["seen_slide_mid"]  # frictions between the range's ends and the prior: their sliding shares between
    assert features["seen_slide_range"][:, 3].mean() > mid[:, 3].mean() > features["seen_slide"][:, 3].mean()
    assert features["seen_slide"][:, 3].mean() > mid[:, 11].mean() > features["seen_slide_range"][:, 11].mean()
    assert features["seen_slide_range"].shape == (data.num_frames, 16)
    lo, prior, hi = (features["seen_slide_range"][:, :8], features["seen_slide"], features["seen_slide_range"][:, 8:])
    assert lo[:, 3].mean() > prior[:, 3].mean() > hi[:, 3].mean()  # less friction, more steps sliding
    _check_streamed_seen_inputs(data, features, cfg, (0, 11))
    with pytest.raises(FileExistsError):
        extract_features(path, progress=False)
    state = tmp_path / "state_only"  # motion=False: the same state features, no contour arrays
    shutil.copytree(data.path, state, ignore=shutil.ignore_patterns("features"))
    extract_features(state, chunk=8, images=False, motion=False, progress=False)
    only = load_features(state)
    assert set(only) == {"plan", "carrier_plan", "carrier_stop", "slide", "object_state", "physics_params"}
    for name in only:
        np.testing.assert_array_equal(only[name], features[name])
    from prefail_jax.labeling.dataset import DatasetError
    from prefail_jax.model.config import ModelConfig
    from prefail_jax.model.data import check_inputs
    with pytest.raises(DatasetError, match="motion"):
        check_inputs(load_dataset(state), only, ModelConfig(inputs=("motion", "plan", "joint_vel")))


def _check_streamed_seen_inputs(data, features, cfg, rows):
    """The streaming predictor's step computes seen_place and seen_slide as the extraction did, frame by
    frame from the same projected contours, the carrier's pose, its carrier_path and the cell's calibration
    (over the first frames of each row, as many as the shortest row has: one compile of the stream)."""
    import jax
    import jax.numpy as jnp

    from prefail_jax.model.config import ModelConfig
    from prefail_jax.model.network import init_variables
    from prefail_jax.perception.features import carrier_path, scenario_contours
    from prefail_jax.perception.place import scenario_cells
    from prefail_jax.predictor import InputError, init_stream, step

    model = ModelConfig(inputs=("motion", "seen_place", "seen_slide", "seen_slide_range", "joint_pos"), window=3,
                        cnn_width=8, image_features=8, motion_features=8, state_features=8, fusion_width=16)
    variables = init_variables(model, 64, jax.random.key(0))
    names = ("seen_place", "seen_slide", "seen_slide_range")

    @jax.jit
    def stream(frames, cell):  # one compile for every row: each streams its first `frames_each` frames
        def body(state, frame):
            state, _ = step(variables, state, frame, model, cell=cell)
            return state, {k: state.buffers[k][-1] for k in names}

        return jax.lax.scan(body, init_stream(model, 64), frames)[1]

    frames_each = int(min(data.offsets[i + 1] - data.offsets[i] for i in rows))
    for i in rows:
        tr, scn = data.trajectory(i), data.scenario.take(np.array([i]))
        poses = [jnp.asarray(np.asarray(tr[k])[None, :frames_each])
                 for k in ("object_pos", "object_quat", "carrier_pos", "carrier_quat")]
        obj, car = scenario_contours(cfg, scn, *poses, 64, 64)  # (1, 2 cameras, T, N, 2)
        one = jax.tree.map(lambda x: jnp.asarray(x)[0], scn)
        frames = {"object_contour": jnp.moveaxis(obj[0], 0, 1), "carrier_contour": jnp.moveaxis(car[0], 0, 1),
                  "carrier_pos": poses[2][0], "carrier_quat": poses[3][0],
                  "joint_pos": jnp.asarray(tr["joint_pos"][:frames_each]),
                  "carrier_path": carrier_path(cfg, one, jnp.asarray(tr["time"][:frames_each], jnp.float32))}
        cell = jax.tree.map(lambda x: x[0], scenario_cells(cfg, scn, 64))
        seen = stream(frames, cell)
        lo, hi = data.offsets[i], data.offsets[i] + frames_each
        np.testing.assert_allclose(np.asarray(seen["seen_place"]), features["seen_place"][lo:hi], atol=1e-4)
        for name in ("seen_slide", "seen_slide_range"):  # a stick-slip step can flip on the place's last digits:
            err = np.abs(np.asarray(seen[name]) - features[name][lo:hi])  # 5 of 1,008 entries 0.014 off, measured;
            assert np.mean(err < 1e-3) > 0.98 and err.max() < 0.15, (name, np.mean(err < 1e-3), err.max())  # 0.07
            # with another MuJoCo build (4.2.0: 0.55% of the entries off): a flip early in a forecast moves its end
        assert np.abs(features["seen_place"][lo + 1:data.offsets[i + 1], 3:5]).max() > 0.01  # it moves on the carrier
    frame = jax.tree.map(lambda x: x[0], frames)
    with pytest.raises(InputError, match="cell's calibration"):
        step(variables, init_stream(model, 64), frame, model)
    with pytest.raises(InputError, match=r"frame\['carrier_path'\]: expected shape \(63, 3\), got missing"):
        step(variables, init_stream(model, 64), {k: v for k, v in frame.items() if k != "carrier_path"}, model,
             cell=cell)


def test_run_killed_after_its_final_rename_is_finished_by_the_same_command(tiny_dataset, tiny_sim, tmp_path,
                                                                          monkeypatch):
    """A kill between the final rename and removing ``.partial``: the same command finishes the
    clean-up and returns the dataset; other settings are refused; the plan is written atomically."""
    from prefail_jax.labeling import pipeline

    out = tmp_path / "done"
    real_rmtree = shutil.rmtree

    def killed_before_cleanup(path, *args, **kwargs):
        if str(path).endswith(".partial"):
            raise KeyboardInterrupt("killed after the rename")
        return real_rmtree(path, *args, **kwargs)

    monkeypatch.setattr(pipeline.shutil, "rmtree", killed_before_cleanup)
    with pytest.raises(KeyboardInterrupt):
        generate_dataset(out, TINY, LabelConfig(), sim=tiny_sim, progress=False)
    monkeypatch.setattr(pipeline.shutil, "rmtree", real_rmtree)
    assert (out / "manifest.json").exists() and (tmp_path / "done.partial").exists()
    assert not list((tmp_path / "done.partial").glob("*.tmp"))  # no half-written plan
    with pytest.raises(FileExistsError, match="other settings"):
        generate_dataset(out, TINY, LabelConfig(curve="linear"), sim=tiny_sim, progress=False)
    data, stats = generate_dataset(out, TINY, LabelConfig(), sim=tiny_sim, progress=False)
    assert stats["finished_earlier"] and not (tmp_path / "done.partial").exists()
    np.testing.assert_array_equal(data.trajectories["t_stop"], tiny_dataset[0].trajectories["t_stop"])
    with pytest.raises(FileExistsError, match="already exists"):
        generate_dataset(out, TINY, LabelConfig(), sim=tiny_sim, progress=False)


def _stand_in_device(monkeypatch, sized: list, calls: list, kill_at: int = 0):
    """The device path stood in for by the native one: ``prepare`` records the batch that sizes it,
    ``label_scenarios`` the batch sizes it labels (and raises at call ``kill_at``, when given)."""
    monkeypatch.setattr(labeler_module.Labeler, "on_device", property(lambda self: True))
    monkeypatch.setattr(labeler_module.Labeler, "prepare",
                        lambda self, scn: sized.append(np.asarray(scn.object_mass).copy()) or {})

    def label_scenarios(self, scn, progress=None):
        calls.append(scn.batch_size)
        if len(calls) == kill_at:
            raise KeyboardInterrupt(f"killed in call {kill_at}")
        rollout = self.sim.rollout(scn)
        return rollout, self.label(scn, rollout)

    monkeypatch.setattr(labeler_module.Labeler, "label_scenarios", label_scenarios)


def test_device_labeller_is_sized_by_the_first_group_even_when_a_run_resumes(tiny_sim, tmp_path, monkeypatch):
    """The device labeller's call size comes from the first batch it sees; a dataset build hands it the
    first group of shards first, also when it is already on disk, so a resumed build labels with the
    same shapes (float32 MJX results depend on the batch). Here a group is one shard."""
    from prefail_jax.labeling import pipeline
    from prefail_jax.labeling.pipeline import shard_scenarios

    monkeypatch.setattr(pipeline, "DEVICE_GROUP", TINY.shard_size)
    sized, calls = [], []
    _stand_in_device(monkeypatch, sized, calls, kill_at=2)
    with pytest.raises(KeyboardInterrupt):
        generate_dataset(tmp_path / "d", TINY, LabelConfig(), sim=tiny_sim, progress=False)
    data, stats = generate_dataset(tmp_path / "d", TINY, LabelConfig(), sim=tiny_sim, progress=False)
    assert stats["resumed_shards"] == 1 and len(data) == TINY.num_trajectories
    first = np.asarray(shard_scenarios(TINY, 0).object_mass)
    assert len(sized) == 2 and all(np.array_equal(s, first) for s in sized)


def test_device_path_labels_a_group_of_shards_at_once_and_writes_each(tiny_sim, tiny_dataset, tmp_path, monkeypatch):
    """On the device, shards are labelled together (one call for the group: its calls fill the
    accelerator) and split again on writing: the same dataset as shard by shard."""
    from prefail_jax.labeling import pipeline

    monkeypatch.setattr(pipeline, "DEVICE_GROUP", 2 * TINY.shard_size)
    sized, calls = [], []
    _stand_in_device(monkeypatch, sized, calls)
    data, stats = generate_dataset(tmp_path / "g", TINY, LabelConfig(), sim=tiny_sim, progress=False)
    assert calls == [TINY.num_trajectories] and sized[0].size == TINY.num_trajectories  # 2 shards, one call
    assert stats["shards"] == 2 and stats["resumed_shards"] == 0
    ref = tiny_dataset[0]
    for k in ("t_fail", "t_stop", "failed", "split", "family"):
        np.testing.assert_array_equal(data.trajectories[k], ref.trajectories[k])
    for k in ("object_pos", "joint_pos"):
        np.testing.assert_array_equal(np.asarray(data.frames[k]), np.asarray(ref.frames[k]))
