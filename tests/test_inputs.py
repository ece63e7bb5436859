"""The input schema and the inputs beyond the paper: known answers for the contours' relative pose, the
plan (the scenario's reference motion) and the privileged object state; the anticipated target; the
metrics' rule for failures without a safe frame."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prefail_jax.perception.features import state_features
from prefail_jax.perception.icp import rotation_matrix
from prefail_jax.evaluation.metrics import CASES, evaluate_risks
from prefail_jax.model.config import ConfigError, ModelConfig, RunConfig
from prefail_jax.model.inputs import SCHEMA
from prefail_jax.perception.features import CARRIER_HORIZONS_S, PLAN_HORIZONS_S, STOP_HORIZONS_S
from prefail_jax.model.network import RiskNet, init_variables, input_shapes
from prefail_jax.perception.relative_motion import relative_pose, relative_size
from prefail_jax.sim import SimConfig, sample_scenarios
from prefail_jax.sim.motion import nominal_reference


def rectangle(cx, cy, hx, hy, angle, n=64):
    """n points along a rectangle's outline (evenly by arc length), rotated by ``angle`` about its centre."""
    corners = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy], [-hx, -hy]])
    seg = np.linalg.norm(np.diff(corners, axis=0), axis=1)
    s = np.linspace(0, seg.sum(), n, endpoint=False)
    k = np.searchsorted(np.cumsum(seg), s, side="right")
    start = np.concatenate([[0], np.cumsum(seg)])[k]
    pts = corners[k] + (corners[k + 1] - corners[k]) * ((s - start) / seg[k])[:, None]
    r = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    return (pts @ r.T + [cx, cy]).astype(np.float32)


def test_relative_pose_of_a_drawn_object_on_a_drawn_carrier():
    carrier = rectangle(100, 80, 40, 20, 0.0)
    obj = rectangle(120, 70, 6, 3, np.pi / 6)  # offset (+20, -10) = half the carrier's half extents
    pose = np.asarray(relative_pose(jnp.asarray(obj), jnp.asarray(carrier)))
    np.testing.assert_allclose(pose[:2], [0.5, -0.5], atol=0.03)
    assert abs(pose[2] - 0.5) < 0.03  # margin to the nearest edge
    aniso = np.hypot(pose[3], pose[4])
    assert 0.4 < aniso < 1.0
    np.testing.assert_allclose(np.arctan2(pose[4], pose[3]), 2 * np.pi / 6, atol=0.05)
    # A rigid motion of the whole image (rotation by 1 rad about a point, then a shift) changes nothing.
    rot = np.asarray(rotation_matrix(jnp.float32(1.0)))
    moved = [pts @ rot.T + [7.0, -3.0] for pts in (obj, carrier)]
    pose2 = np.asarray(relative_pose(jnp.asarray(moved[0]), jnp.asarray(moved[1])))
    np.testing.assert_allclose(pose2, pose, atol=2e-3)
    # Off the panel: the margin goes negative.
    off = np.asarray(relative_pose(jnp.asarray(rectangle(150, 80, 5, 5, 0.0)), jnp.asarray(carrier)))
    assert off[2] < 0 and off[0] > 1.0


def test_relative_size_of_a_drawn_object_on_a_drawn_carrier():
    """A 12 x 6 rectangle on an 80 x 40 one: the outline's second moments along its axes are
    a^2 (a / 3 + b) / (a + b) and b^2 (b / 3 + a) / (a + b) for half sizes a, b (20 and 7 px^2)."""
    carrier = rectangle(100, 80, 40, 20, 0.3)
    obj = rectangle(120, 70, 6, 3, np.pi / 6)
    size = np.asarray(relative_size(jnp.asarray(obj), jnp.asarray(carrier)))
    np.testing.assert_allclose(size, [np.sqrt(20 / 3200), np.sqrt(7 / 3200), 72 / 3200], rtol=2e-3)
    # A rigid motion and a scaling of the whole image change nothing; a larger object is larger.
    rot = np.asarray(rotation_matrix(jnp.float32(1.0)))
    moved = [(2.0 * pts) @ rot.T + [7.0, -3.0] for pts in (obj, carrier)]
    np.testing.assert_allclose(np.asarray(relative_size(jnp.asarray(moved[0]), jnp.asarray(moved[1]))), size, rtol=1e-4)
    big = np.asarray(relative_size(jnp.asarray(rectangle(120, 70, 12, 6, 0.0)), jnp.asarray(carrier)))
    np.testing.assert_allclose(big, size * [2, 2, 4], rtol=2e-3)


def test_plan_equals_the_reference_motion_and_object_state_known_answer():
    cfg = SimConfig()
    scn = sample_scenarios(jax.random.key(3), cfg, 2)
    t = 30
    time = jnp.broadcast_to(jnp.arange(t, dtype=jnp.float32) / 30.0, (2, t))
    carrier_pos = jnp.zeros((2, t, 3)).at[..., 2].set(0.5)
    carrier_quat = jnp.zeros((2, t, 4)).at[..., 0].set(1.0)
    obj = jnp.stack([0.05 + 0.01 * jnp.arange(t), jnp.full(t, -0.02), jnp.full(t, 0.53)], -1)  # 0.3 m/s in x
    obj = jnp.broadcast_to(obj, (2, t, 3))
    first = jnp.broadcast_to(jnp.arange(t) == 0, (2, t))
    plan, state = state_features(scn, time, obj, carrier_quat, carrier_pos, carrier_quat, first, 30.0)
    assert plan.shape == (2, t, 6 * len(PLAN_HORIZONS_S)) and state.shape == (2, t, SCHEMA["object_state"].size)
    for k, h in enumerate(PLAN_HORIZONS_S):
        for b in range(2):
            _, qd = nominal_reference(jax.tree.map(lambda x: x[b], scn), time[b] + h)
            np.testing.assert_allclose(plan[b, :, 6 * k:6 * (k + 1)], qd, atol=1e-5)
    s = np.asarray(state[0])
    np.testing.assert_allclose(s[:, :3], np.asarray(obj[0]) - [0, 0, 0.5], atol=1e-6)  # position, carrier frame
    np.testing.assert_allclose(s[1:, 3:6], np.tile([0.3, 0.0, 0.0], (t - 1, 1)), atol=1e-4)  # velocity
    np.testing.assert_allclose(s[0, 3:6], 0.0)
    half = np.asarray(scn.panel_half_size[0])
    np.testing.assert_allclose(s[0, 6:8], (half - [0.05, 0.02]) / half, atol=1e-6)  # margins
    np.testing.assert_allclose(s[:, 8:11], np.tile([0, 0, -1.0], (t, 1)), atol=1e-6)  # gravity
    np.testing.assert_allclose(s[:, 11:14], np.tile([0, 0, 1.0], (t, 1)), atol=1e-6)  # object up axis


def test_slide_forecast_known_answers():
    """The ``slide`` input: held by a friction far above any push, the object stays (margin as now, no
    displacement, no sliding); without friction it slides along the moving plan; each branch is the
    sliding-block model over the carrier's kinematics of that branch."""
    from prefail_jax.perception.features import slide_features
    from prefail_jax.perception.place import SLIDE_DT_S, SLIDE_PLAN_S
    from prefail_jax.sim.world import carrier_kinematics, coulomb_slide

    cfg = SimConfig()
    scn = sample_scenarios(jax.random.key(5), cfg, 1)
    time = jnp.array([[0.0, 1.0, 2.0]])
    pos = jnp.broadcast_to(jnp.array([0.03, -0.02]), (1, 3, 2))
    vel = jnp.zeros((1, 3, 2))
    held = np.asarray(slide_features(cfg, scn, time, pos, vel, jnp.array([100.0])))
    half = np.asarray(scn.panel_half_size[0])
    for branch in (0, 4):
        np.testing.assert_allclose(held[0, :, branch], np.min((half - [0.03, 0.02]) / half), atol=1e-6)
        np.testing.assert_allclose(held[0, :, branch + 1:branch + 4], 0.0, atol=1e-7)
    free = np.asarray(slide_features(cfg, scn, time, pos, vel, jnp.array([0.0])))
    assert free[0, 1:, 3].min() > 0.5 and np.abs(free[0, 1:, 1:3]).max() > 0.05  # the moving plan
    one = jax.tree.map(lambda x: x[0], scn)
    steps = SLIDE_DT_S * np.arange(1, round(SLIDE_PLAN_S / SLIDE_DT_S) + 1)
    path, _ = coulomb_slide(carrier_kinematics(cfg, one, 1.0 + steps)[0], pos[0, 1], vel[0, 1], 0.0, SLIDE_DT_S)
    np.testing.assert_allclose(free[0, 1, 1:3], (np.asarray(path[-1]) - [0.03, -0.02]) / half, atol=1e-4)


def test_schema_drives_the_network_inputs():
    cfg = ModelConfig(inputs=("rel_pose", "plan", "object_state", "past_risk"), fusion_width=16,
                      motion_features=8, state_features=8)
    shapes = input_shapes(cfg, 16)
    assert shapes == {"rel_pose": ((5, 10), jnp.float32), "plan": ((5, 36), jnp.float32),
                      "object_state": ((5, 14), jnp.float32), "past_risk": ((4,), jnp.float32)}
    assert cfg.observation_inputs == ("rel_pose",) and cfg.state_inputs == ("plan", "object_state")
    v = init_variables(cfg, 16, jax.random.key(0))
    assert set(v["norm"]) == {"rel_pose_mean", "rel_pose_std", "plan_mean", "plan_std", "object_state_mean",
                              "object_state_std"}
    window = {k: jnp.ones((3,) + s, d) for k, (s, d) in shapes.items()}
    base = RiskNet(cfg).apply(v, window)
    moved = RiskNet(cfg).apply(v, {**window, "plan": window["plan"] * 4.0})
    assert base.shape == (3,) and float(jnp.max(jnp.abs(base - moved))) > 1e-5
    with pytest.raises(ConfigError, match="unknown"):
        RunConfig().with_overrides(['model.inputs=["motion", "lidar"]'])
    with pytest.raises(ConfigError, match="repeated"):
        RunConfig().with_overrides(['model.inputs=["motion", "motion"]'])


def test_anticipated_target_moves_t_stop_earlier(tmp_path):
    from conftest import make_synthetic_dataset

    from prefail_jax.perception.features import load_features
    from prefail_jax.labeling.dataset import load_dataset
    from prefail_jax.model.data import WindowSource

    data = load_dataset(make_synthetic_dataset(tmp_path / "syn", n=12, length=20), check_finite=False)
    features = load_features(data)
    cfg = ModelConfig()
    plain = WindowSource.build(data, features, cfg, "train")
    early = WindowSource.build(data, features, cfg, "train", anticipation=3)
    i = int(np.flatnonzero(data.trajectories["failed"] & (data.trajectories["t_stop"] >= 5))[0])
    lo, ts = int(data.offsets[i]), int(data.trajectories["t_stop"][i])
    np.testing.assert_array_equal(plain.label[lo:lo + ts + 2], data.frames["label"][lo:lo + ts + 2])
    assert early.label[lo + ts - 3] == 0 and early.label[lo + ts - 2] == 1
    assert abs(float(early.risk[lo + ts - 3]) - 0.5) < 1e-6
    ok = ~data.trajectories["failed"].astype(bool)
    j = int(np.flatnonzero(ok)[0])
    assert not early.label[data.offsets[j]:data.offsets[j + 1]].any()


def test_unpreventable_failures_are_never_a_true_positive():
    risk = np.zeros((4, 10))
    risk[0, 2:] = 0.9  # failure without a safe frame, alarm: too late by definition (FP-2)
    risk[2, 3:] = 0.9  # preventable failure, alarm at 3 <= t_stop 5: TP
    failed = np.array([True, True, True, False])
    t_stop = np.array([-1, -1, 5, -1])
    summary, _, cases = evaluate_risks(risk, np.full(4, 10), failed, t_stop)
    assert [CASES[c] for c in cases] == ["FP-2", "FN", "TP", "TN"]
    assert summary["TP"] == 1 and summary["FP-2"] == 1 and summary["FN"] == 1


def test_debounced_alarm_rule_known_answer():
    from prefail_jax.evaluation.metrics import alarm_frames

    risk = np.array([[0, .6, 0, .6, .6, .6, 0], [.6, .6, 0, 0, 0, 0, 0], [0, 0, 0, 0, .7, .7, .7]])
    np.testing.assert_array_equal(alarm_frames(risk), [1, 0, 4])
    np.testing.assert_array_equal(alarm_frames(risk, consecutive=2), [4, 1, 5])
    np.testing.assert_array_equal(alarm_frames(risk, consecutive=3), [5, -1, 6])
    np.testing.assert_array_equal(alarm_frames(risk, np.array([7, 7, 6]), consecutive=3), [5, -1, -1])


def test_quality_yardstick_on_a_small_dataset_beats_the_constant_predictor(tmp_path):
    """benchmarks/quality.py end to end on a synthetic dataset whose privileged state announces the
    failures: the physics table, and a privileged ceiling above the never-alarm floor."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    from conftest import make_synthetic_dataset

    data = make_synthetic_dataset(tmp_path / "syn", n=60, length=24)
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "benchmarks/quality.py", "--dataset", str(data), "--out", str(tmp_path / "q"),
                          "--epochs", "3", "--anticipation", "0", "--no-progress", "--ceilings",
                          "privileged object state + robot",
                          "--set", "model.fusion_width=32", "model.state_features=32", "train.batch_size=32",
                          "train.warmup_steps=4", "train.steps_per_epoch=32"],
                         capture_output=True, text=True, cwd=str(root), timeout=900)
    assert out.returncode == 0, out.stderr[-2000:]
    record = json.loads((tmp_path / "q" / "quality.json").read_text())
    assert record["physics"]["trajectories"] == "60"
    rows = record["ceilings"]
    floor = rows["constant 0 (never an alarm)"]["paper_rule"]
    ceiling = rows["privileged object state + robot, anticipation 0"]["paper_rule"]
    assert floor["recall"] == 0.0 and ceiling["TP"] > 0
    assert ceiling["accuracy"] > floor["accuracy"], (ceiling, floor)
    assert "## Ceilings" in (tmp_path / "q" / "quality.md").read_text()


def test_schema_shapes_match_the_horizons_the_features_are_computed_at():
    """model.inputs states shapes as numbers (the model imports no perception); they must match."""
    assert SCHEMA["plan"].shape == (6 * len(PLAN_HORIZONS_S),)
    assert SCHEMA["carrier_plan"].shape == (6 * len(CARRIER_HORIZONS_S),)
    assert SCHEMA["carrier_stop"].shape == (6 * len(STOP_HORIZONS_S),)
    assert SCHEMA["slide"].shape == (8,)


def test_schema_table_loads_and_refuses_bad_rows(tmp_path):
    """``inputs.toml`` gives the built-in rows in order (the paper's inputs among them, images with their
    size placeholder); a table with an unknown branch, a missing field or a repeated name is refused with
    the row named."""
    from prefail_jax.model.inputs import PAPER_INPUTS, load_table

    assert list(load_table()) == list(SCHEMA)[:len(load_table())] and set(PAPER_INPUTS) <= set(SCHEMA)
    assert SCHEMA["images"].shape == (2, 0, 0, 3) and SCHEMA["motion"].size == 6
    row = '[[input]]\nname = "{}"\nsource = "features"\nshape = [3]\ndtype = "float32"\nbranch = "{}"\ndoc = "d"\n'
    cases = {"branch": row.format("a", "E9"), "fields": row.format("a", "state").replace('doc = "d"\n', ""),
             "repeated": row.format("a", "state") + row.format("a", "state")}
    reasons = {"branch": "branch 'E9' is not one of", "fields": "expected the fields", "repeated": "name is taken"}
    for name, text in cases.items():
        path = tmp_path / f"{name}.toml"
        path.write_text(text)
        with pytest.raises(ValueError, match=rf"\.toml, input [01] \('a'\): .*{reasons[name]}"):
            load_table(path)
    (tmp_path / "ok.toml").write_text(row.format("a", "state") + row.format("b", "observation"))
    ok = load_table(tmp_path / "ok.toml")
    assert list(ok) == ["a", "b"] and ok["b"].branch == "observation" and ok["a"].shape == (3,)
