"""Metrics on hand-built cases; the predictor is pure (jit, vmap, scan agree); evaluation feeds its own
predicted past risks; raw-input streaming equals the features variant; input validation."""

import dataclasses
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import make_synthetic_dataset

from prefail_jax.evaluation import evaluate_split, predict_dataset
from prefail_jax.perception.features import load_features
from prefail_jax.labeling.dataset import load_dataset
from prefail_jax.evaluation.metrics import CASES, FN, FP1, FP2, TN, TP, alarm_frames, classify, evaluate_risks, summarize
from prefail_jax.model.config import ModelConfig
from prefail_jax.model.network import init_variables
from prefail_jax.predictor import (InputError, init_stream, predict, run_stream, step, step_features)


def test_metrics_hand_built_cases():
    # Six trajectories of 10 frames: TP (alarm 3, t_stop 6), TP alarm exactly at t_stop (5), FP-2
    # (alarm 8 > t_stop 4), FN, FP-1, TN.
    risk = np.zeros((6, 10))
    risk[0, 3:] = 0.9
    risk[1, 5:] = 0.5
    risk[2, 8:] = 0.7
    risk[3, :] = 0.2
    risk[4, 2] = 0.6
    failed = np.array([1, 1, 1, 1, 0, 0], bool)
    t_stop = np.array([6, 5, 4, 7, -1, -1])
    summary, t_pred, cases = evaluate_risks(risk, np.full(6, 10), failed, t_stop)
    np.testing.assert_array_equal(t_pred, [3, 5, 8, -1, 2, -1])
    np.testing.assert_array_equal(cases, [TP, TP, FP2, FN, FP1, TN])
    assert summary["TP"] == 2 and summary["FP-1"] == 1 and summary["FP-2"] == 1 and summary["FN"] == 1
    assert summary["precision"] == pytest.approx(2 / 4)
    assert summary["recall"] == pytest.approx(2 / 3)
    assert summary["accuracy"] == pytest.approx(3 / 6)
    assert summary["eta"] == pytest.approx((3 / 6 + 5 / 5) / 2)
    # An alarm in the padding past a trajectory's end does not count.
    assert alarm_frames(risk[2:3], np.array([8]))[0] == -1


def test_metrics_edge_cases():
    # No failures, no alarms: everything TN; precision, recall and eta undefined (NaN), accuracy 1.
    s = summarize(classify(np.full(4, -1), np.zeros(4, bool), np.full(4, -1)), np.full(4, -1), np.full(4, -1))
    assert s["TN"] == 4 and s["accuracy"] == 1.0
    assert np.isnan(s["precision"]) and np.isnan(s["recall"]) and np.isnan(s["eta"])
    # All failures, no alarms: recall 0, precision undefined.
    s = summarize(classify(np.full(3, -1), np.ones(3, bool), np.array([4, 5, 6])), np.full(3, -1),
                  np.array([4, 5, 6]))
    assert s["FN"] == 3 and s["recall"] == 0.0 and np.isnan(s["precision"])
    # t_stop = 0 with an alarm at frame 0 is a TP with timeliness 1.
    s = summarize(classify(np.array([0]), np.array([True]), np.array([0])), np.array([0]), np.array([0]))
    assert s["TP"] == 1 and s["eta"] == 1.0
    # A failure without a safe frame (t_stop = -1) can never be in time: an alarm is FP-2, none FN.
    assert list(classify(np.array([1, -1]), np.array([True, True]), np.array([-1, -1]))) == [FP2, FN]
    with pytest.raises(ValueError, match="NaN"):
        alarm_frames(np.array([[0.1, np.nan]]))
    assert CASES == ("TP", "TN", "FN", "FP-1", "FP-2")


CFG = ModelConfig(cnn_width=8, image_features=16, motion_features=16, state_features=16, fusion_width=32)


@pytest.fixture(scope="module")
def model():
    return init_variables(CFG, 16, jax.random.key(5))


def _frames(key, t=12, size=16):
    ks = jax.random.split(key, 5)
    return {"images": jax.random.randint(ks[0], (t, 2, size, size, 3), 0, 256).astype(jnp.uint8),
            "motion": jax.random.normal(ks[1], (t, 6)), "ee_pos": jax.random.normal(ks[2], (t, 3)),
            "joint_pos": jax.random.normal(ks[3], (t, 6)), "joint_vel": jax.random.normal(ks[4], (t, 6))}


def test_predict_is_pure_and_vmaps(model):
    frames = _frames(jax.random.key(0))
    m = CFG.window
    window = {k: jnp.stack([v[i:i + m] for i in range(4)]) for k, v in frames.items()}
    window["past_risk"] = jax.random.uniform(jax.random.key(1), (4, m - 1))
    eager = predict(model, window, CFG)
    again = predict(model, window, CFG)
    jitted = jax.jit(predict, static_argnames="cfg")(model, window, CFG)
    np.testing.assert_array_equal(np.asarray(eager), np.asarray(again))
    np.testing.assert_allclose(np.asarray(jitted), np.asarray(eager), rtol=1e-5, atol=1e-6)
    items = [predict(model, jax.tree.map(lambda x: x[i:i + 1], window), CFG)[0] for i in range(4)]
    np.testing.assert_allclose(np.asarray(items), np.asarray(eager), rtol=1e-5, atol=1e-6)


def test_stream_in_scan_equals_predict_on_windows(model):
    frames = _frames(jax.random.key(2))
    risks = np.asarray(run_stream(model, frames, CFG))
    m = CFG.window
    assert np.all(risks[:m - 1] == 0.0)  # warm-up
    past = np.zeros(len(risks))
    for i in range(m - 1, len(risks)):
        window = {k: v[None, i - m + 1:i + 1] for k, v in frames.items()}
        window["past_risk"] = jnp.asarray(past[None, i - m + 1:i], jnp.float32)
        past[i] = float(predict(model, window, CFG)[0])
    np.testing.assert_allclose(risks, past, rtol=1e-4, atol=1e-5)
    # vmapped over trajectories equals one by one.
    two = jax.tree.map(lambda a, b: jnp.stack([a, b]), frames, _frames(jax.random.key(3)))
    batched = jax.vmap(lambda f: run_stream(model, f, CFG))(two)
    np.testing.assert_allclose(np.asarray(batched[0]), risks, rtol=1e-5, atol=1e-6)


def test_raw_stream_equals_features_stream(model):
    """Contours in, ICP inside the step: the same risks as precomputed motion from the same contours."""
    from prefail_jax.perception.relative_motion import relative_motion

    rng = np.random.default_rng(0)
    t, n = 10, 64
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    base = np.stack([20 * np.cos(ang), 12 * np.sin(ang)], -1) + 32
    shift = np.cumsum(rng.normal(0, 0.4, (2, 2, t, 2)), axis=2)  # (body, cam, t, 2)
    contours = np.broadcast_to(base, (2, 2, t, n, 2)) + shift[..., None, :]
    contours = jnp.asarray(contours, jnp.float32)
    motion = relative_motion(contours[0], contours[1])  # (t, 6)
    frames = _frames(jax.random.key(4), t)
    frames["motion"] = motion
    with_features = np.asarray(run_stream(model, frames, CFG))
    raw = {k: v for k, v in frames.items() if k != "motion"}
    raw["object_contour"] = jnp.moveaxis(contours[0], 1, 0)  # (t, cam, N, 2)
    raw["carrier_contour"] = jnp.moveaxis(contours[1], 1, 0)
    from_raw = np.asarray(run_stream(model, raw, CFG, raw=True))
    np.testing.assert_allclose(from_raw, with_features, rtol=1e-4, atol=1e-5)
    # A model that reads the contours' relative pose gets it computed inside the step as well.
    from prefail_jax.perception.relative_motion import relative_pose

    cfg = dataclasses.replace(CFG, inputs=CFG.inputs + ("rel_pose",))
    variables = init_variables(cfg, 16, jax.random.key(6))
    pose = jnp.moveaxis(relative_pose(contours[0], contours[1]), 0, 1).reshape(t, 10)
    with_pose = np.asarray(run_stream(variables, {**frames, "rel_pose": pose}, cfg))
    np.testing.assert_allclose(np.asarray(run_stream(variables, raw, cfg, raw=True)), with_pose, rtol=1e-4, atol=1e-5)
    # One that reads the size and the slip bounds gets them from the contours, the ICP motion and the
    # carrier's force now (the frame's carrier_plan, or carrier_force).
    from prefail_jax.perception.slip import slip_bounds, threshold_px

    from prefail_jax.perception.relative_motion import relative_size

    cfg = dataclasses.replace(CFG, inputs=CFG.inputs + ("rel_pose", "rel_size", "slip_bound"))
    variables = init_variables(cfg, 16, jax.random.key(7))
    plan = jnp.asarray(rng.normal(0, 0.3, (t, 66)) + np.eye(66)[2], jnp.float32)  # normal force about 1 g
    bound = slip_bounds(motion[None], plan[None, :, :3], threshold_px(16))[0]  # the images' side sets the pixels
    assert 0 < float(bound[-1, 3]) < 1  # some frames slip, some do not
    size = jnp.moveaxis(relative_size(contours[0], contours[1]), 0, 1).reshape(t, 6)
    with_bound = np.asarray(run_stream(variables, {**frames, "rel_pose": pose, "rel_size": size, "slip_bound": bound},
                                       cfg))
    from_raw = np.asarray(run_stream(variables, {**raw, "carrier_plan": plan}, cfg, raw=True))
    np.testing.assert_allclose(from_raw, with_bound, rtol=1e-4, atol=1e-5)
    # a robot passes only the force now (3,): the same risks
    from_force = np.asarray(run_stream(variables, {**raw, "carrier_force": plan[:, :3]}, cfg, raw=True))
    np.testing.assert_allclose(from_force, with_bound, rtol=1e-4, atol=1e-5)
    with pytest.raises(InputError, match="'carrier_force' \\(3,\\) or 'carrier_plan' \\(66,\\); got neither"):
        run_stream(variables, raw, cfg, raw=True)


def test_raw_stream_at_the_centroid_reference_equals_its_features():
    """With motion taken at the object's t0 centroid (``reference="centroid"``), the streaming step's ICP
    motion and slip bounds equal ``relative_motion`` and ``slip_bounds`` at that reference, and differ from
    the origin's where the object turns."""
    from prefail_jax.perception.icp import rotation_matrix
    from prefail_jax.perception.relative_motion import relative_motion
    from prefail_jax.perception.slip import slip_bounds, threshold_px

    rng = np.random.default_rng(1)
    t, n = 10, 64
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    turn = np.cumsum(rng.normal(0, 0.05, t))  # the object turns about its centroid, away from the origin
    rot = np.asarray(rotation_matrix(jnp.asarray(turn)))  # (t, 2, 2)
    obj = np.einsum("tij,nj->tni", rot, np.stack([6 * np.cos(ang), 3 * np.sin(ang)], -1)) + 40
    car = np.broadcast_to(np.stack([20 * np.cos(ang), 12 * np.sin(ang)], -1) + 32, obj.shape)
    contours = jnp.asarray(np.stack([np.stack([obj, obj]), np.stack([car, car])])
                           + rng.normal(0, 0.05, (2, 2, t, n, 2)), jnp.float32)  # (body, cam, t, N, 2)
    cfg = dataclasses.replace(CFG, inputs=CFG.inputs + ("slip_bound",))
    variables = init_variables(cfg, 16, jax.random.key(8))
    plan = jnp.asarray(rng.normal(0, 0.3, (t, 66)) + np.eye(66)[2], jnp.float32)
    frames = _frames(jax.random.key(9), t)
    raw = {k: v for k, v in frames.items() if k != "motion"}
    raw.update(object_contour=jnp.moveaxis(contours[0], 1, 0), carrier_contour=jnp.moveaxis(contours[1], 1, 0),
               carrier_plan=plan)
    risks = {}
    for ref in ("origin", "centroid"):
        motion = relative_motion(contours[0], contours[1], reference=ref)
        bound = slip_bounds(motion[None], plan[None, :, :3], threshold_px(16, ref))[0]
        want = np.asarray(run_stream(variables, {**frames, "motion": motion, "slip_bound": bound}, cfg))
        risks[ref] = np.asarray(run_stream(variables, raw, cfg, raw=True, reference=ref))
        np.testing.assert_allclose(risks[ref], want, atol=3e-4)  # float32 ICP: batched against one by one
    assert np.abs(risks["origin"] - risks["centroid"]).max() > 0.05  # the turn shows at the origin only
    assert threshold_px(64, "centroid") == (0.1, np.inf)
    with pytest.raises(InputError, match="reference: unknown 'corner'"):
        init_stream(cfg, 16, reference="corner")


def test_a_checkpoint_is_scored_only_on_motion_taken_where_its_own_was():
    from types import SimpleNamespace

    from prefail_jax.errors import DatasetError
    from prefail_jax.evaluation import check_features_match

    ckpt = SimpleNamespace(model=CFG, features={"n_points": 64, "reference": "centroid"})
    check_features_match(ckpt, SimpleNamespace(manifest={"reference": "centroid"}))
    with pytest.raises(DatasetError, match="reference 'centroid', but these features took it at 'origin'"):
        check_features_match(ckpt, SimpleNamespace(manifest={}))  # written before the choice: the origin
    no_motion = SimpleNamespace(model=dataclasses.replace(CFG, inputs=("ee_pos",)), features={"reference": "centroid"})
    check_features_match(no_motion, SimpleNamespace(manifest={}))  # reads no motion: any features do


def test_input_validation(model):
    frames = _frames(jax.random.key(0))
    m = CFG.window
    window = {k: v[None, :m] for k, v in frames.items()}
    window["past_risk"] = jnp.zeros((1, m - 1))
    with pytest.raises(InputError, match="missing 'motion'"):
        predict(model, {k: v for k, v in window.items() if k != "motion"}, CFG)
    with pytest.raises(InputError, match="shape"):
        predict(model, {**window, "ee_pos": window["ee_pos"][..., :2]}, CFG)
    with pytest.raises(InputError, match="uint8"):
        predict(model, {**window, "images": window["images"].astype(jnp.float32)}, CFG)
    with pytest.raises(InputError, match="non-finite"):
        predict(model, {**window, "joint_vel": window["joint_vel"].at[0, 0, 0].set(jnp.nan)}, CFG)
    state = init_stream(CFG, 16)
    frame = {k: v[0] for k, v in frames.items()}
    with pytest.raises(InputError, match="object_contour"):
        step(model, state, frame, CFG)
    with pytest.raises(InputError, match="shape"):
        step_features(model, state, {**frame, "motion": frame["motion"][:3]}, CFG)


def test_evaluation_feeds_predicted_past_risks(tmp_path, model):
    """Evaluation must never read the ground-truth risks: overwriting them changes nothing, while the
    same model given ground-truth past risks would predict differently."""
    path = make_synthetic_dataset(tmp_path / "d", n=20)
    data, features = load_dataset(path), load_features(path)
    traj = data.split("test")
    risks, lengths = predict_dataset(model, CFG, data, features, traj)
    risk_file = path / "frames" / "risk.npy"
    gt = np.load(risk_file)
    np.save(risk_file, np.clip(1.0 - gt, 0, 1).astype(np.float32))  # nonsense labels, same shape
    data2 = load_dataset(path)
    risks2, _ = predict_dataset(model, CFG, data2, load_features(path), traj)
    np.testing.assert_array_equal(risks, risks2)
    # The model does read past risks: feeding the (changed) ground truth gives other numbers.
    i = int(traj[0])
    lo = int(data2.offsets[i])
    m = CFG.window
    window = {k: jnp.asarray(np.asarray(features[k] if k in ("images", "motion") else data2.frames[k])
                             [lo + 6 - m + 1:lo + 7])[None] for k in ("images", "motion", "ee_pos", "joint_pos",
                                                                      "joint_vel")}
    window["past_risk"] = jnp.asarray(np.asarray(data2.frames["risk"])[lo + 6 - m + 1:lo + 6])[None]
    assert abs(float(predict(model, window, CFG)[0]) - risks[0, 6]) > 1e-4
    result = evaluate_split(model, CFG, data, features, "test")
    assert result["evaluated"] == traj.size and result["excluded"] == {}


def test_causal_risks_equal_streaming(model):
    from prefail_jax.predictor import causal_risks

    frames = jax.tree.map(lambda a, b: np.stack([np.asarray(a), np.asarray(b)]), _frames(jax.random.key(7)),
                          _frames(jax.random.key(8)))
    fast = causal_risks(model, frames, CFG, encode_batch=7)  # batches that do not divide B * T
    for i in range(2):
        stream = np.asarray(run_stream(model, jax.tree.map(lambda x: jnp.asarray(x[i]), frames), CFG))
        np.testing.assert_allclose(fast[i], stream, rtol=1e-4, atol=1e-5)


def test_report_files(tmp_path, model):
    import json

    from prefail_jax.evaluation.report import write_report

    path = make_synthetic_dataset(tmp_path / "d", n=20)
    data, features = load_dataset(path), load_features(path)
    result = evaluate_split(model, CFG, data, features, "test")
    paths = write_report(tmp_path / "out", result, data, {"note": "test"})
    metrics = json.loads(paths["metrics"].read_text())  # valid JSON: NaN written as null
    assert metrics["evaluated"] == result["evaluated"] and len(metrics["threshold_sweep"]) == 19
    assert metrics["overall"]["TP"] + metrics["overall"]["FN"] + metrics["overall"]["FP-2"] == int(
        result["failed"].sum())
    text = paths["report"].read_text()
    assert "| all |" in text and "paper, PREFAIL" in text
    for key in ("examples", "sweep"):
        assert paths[key].stat().st_size > 1000
