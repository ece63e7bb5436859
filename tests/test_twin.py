"""prefail_jax.twin, the particle-filter twin as a library: a robot's seen rollout holds what it knows and no
more (the state filter forecasts from it exactly as from the simulator's own rollout), the true constants read
exactly foresee the falls, members stand side by side, the rule's alarm is the first restart over the share,
and bad settings and inputs are refused."""

import dataclasses

import jax
import numpy as np
import pytest

from prefail_jax.configkit import ConfigError
from prefail_jax.sim.world import compile_scene
from prefail_jax.twin import (GROUPS, StateGains, TwinConfig, TwinForecast, forecast, grid_alarms, paper_rule,
                              read_constants,
                              reading_params, seen_rollout, simulated_robot, true_params)

N, STRIDE, LOOK = 6, 5, 20
EXACT = TwinConfig(particles=2, stride=STRIDE, look=LOOK, known=tuple(GROUPS), known_error=0.0, friction_error=0.0,
                   spread_known=False)
"""Every constant read exactly: each hypothesis is the truth."""


@pytest.fixture(scope="module")
def case(default_cfg, native_batch):
    scn, rollout = native_batch
    rows = np.arange(N)
    sub = jax.tree.map(lambda x: np.asarray(x)[rows], rollout)
    t_fail = np.asarray(sub.fail_frame)
    length = np.where(t_fail >= 0, t_fail + 1, np.asarray(sub.time).shape[1])
    info = compile_scene(default_cfg, default_cfg.object.families[0])
    adr = info.object_qpos_adr
    seen = seen_rollout(default_cfg, scn.take(rows), sub.qpos[..., info.arm_qpos_adr],
                        sub.qvel[..., info.arm_dof_adr], sub.qpos[..., adr:adr + 7])
    return scn.take(rows), sub, seen, t_fail, length, info


def test_seen_rollout_keeps_the_arm_and_the_seen_pose_and_knows_no_object_velocity(default_cfg, case):
    scn, sub, seen, _, _, info = case
    for name in ("carrier_pos", "carrier_quat", "object_pos", "object_quat", "joint_pos"):
        np.testing.assert_array_equal(getattr(seen, name), getattr(sub, name))
    dof = info.object_dof_adr
    assert (seen.qvel[..., dof:dof + 6] == 0).all()
    np.testing.assert_array_equal(seen.qvel[..., info.arm_dof_adr], sub.qvel[..., info.arm_dof_adr])
    with pytest.raises(ValueError, match=r"object_pose \(N, T, 7\)"):
        seen_rollout(default_cfg, scn, sub.joint_pos, sub.joint_vel, sub.object_pos)


def test_the_state_filter_forecasts_from_what_a_robot_knows_only(default_cfg, native_sim, case):
    """velocity own never reads the object's true velocity: the seen rollout (object velocity 0) forecasts bit
    for bit as the simulator's own rollout; and with every constant read exactly the hypotheses foresee the
    rollouts' falls."""
    scn, sub, seen, t_fail, length, _ = case
    readings = true_params(default_cfg, scn)
    robot = forecast(native_sim, scn, seen, length, readings, EXACT, jax.random.key(0))
    again = forecast(native_sim, scn, sub, length, readings, EXACT, jax.random.key(0))
    np.testing.assert_array_equal(robot.fall_in, again.fall_in)
    np.testing.assert_array_equal(robot.weight, again.weight)
    grid = robot.grid
    np.testing.assert_array_equal(grid, np.arange(0, length.max(), STRIDE))
    inside = grid[None] < length[:, None]
    ahead = t_fail[:, None] - grid[None]
    expect = np.where((t_fail[:, None] >= 0) & (ahead < LOOK), ahead, LOOK + 1)
    hit = np.abs(robot.fall_in[:, 0] - expect) <= 2
    assert hit[inside].mean() > 0.9, hit[inside].mean()
    np.testing.assert_allclose(robot.weight.sum(1)[inside], 1.0)
    alarm = robot.first_alarm(length, LOOK, 0.5)
    failed = t_fail >= 0
    assert failed.any() and (~failed).any()
    assert ((alarm >= 0) == failed).mean() >= 5 / 6, (alarm, t_fail)


def test_every_sight_weighs_only_what_tells_hypotheses_apart(default_cfg, native_sim, case):
    """Weighing each restart by all the sights of its stride (``sights`` = stride) changes the weights only
    where hypotheses differ: with every constant read exactly (identical hypotheses) the forecast is the one
    sight's bit for bit; with readings 5% off the hypotheses part, and the weights follow the extra sights."""
    scn, _, seen, _, length, _ = case
    readings = true_params(default_cfg, scn)
    every = dataclasses.replace(EXACT, sights=STRIDE)
    one, each = (forecast(native_sim, scn, seen, length, readings, cfg, jax.random.key(0)) for cfg in (EXACT, every))
    np.testing.assert_array_equal(one.fall_in, each.fall_in)
    np.testing.assert_array_equal(one.weight, each.weight)
    off = dict(known=("mass", "com"), known_error=0.05, spread_known=True, particles=4, resample_below=0.0)
    apart = [forecast(native_sim, scn, seen, length, readings, dataclasses.replace(cfg, **off), jax.random.key(0))
             for cfg in (EXACT, every)]
    inside = apart[0].grid[None] < length[:, None]
    np.testing.assert_allclose(apart[1].weight.sum(1)[inside], 1.0)
    assert not np.allclose(apart[0].weight[:, :, 1:], apart[1].weight[:, :, 1:])
    np.testing.assert_array_equal(apart[0].fall_in, apart[1].fall_in)  # never resampled: the same restarts


def test_members_stand_side_by_side(default_cfg, native_sim, case):
    scn, sub, seen, _, length, _ = case
    twin = dataclasses.replace(EXACT, members=2, known=("mass", "com"), spread_known=True, known_error=0.05)
    fc = forecast(native_sim, scn, seen, length, read_constants(true_params(default_cfg, scn), 0.05,
                                                                  jax.random.key(5)), twin, jax.random.key(1))
    assert fc.fall_in.shape == (N, 4, fc.grid.size) and fc.resampled.shape == (N, 2)
    inside = fc.grid[None] < length[:, None]
    np.testing.assert_allclose(fc.weight[:, :2].sum(1)[inside], 0.5)
    np.testing.assert_allclose(fc.weight[:, 2:].sum(1)[inside], 0.5)


def test_first_alarm_is_the_first_restart_over_the_share_within_the_trajectory():
    fall_in = np.array([[[50, 3, 2, 1]], [[50, 50, 50, 50]], [[50, 50, 50, 2]]])  # (3 trajectories, 1, 4 restarts)
    fc = TwinForecast(grid=np.array([0, 3, 6, 9]), fall_in=fall_in, weight=np.ones_like(fall_in, float),
                      params=np.zeros((3, 1, 8)), resampled=np.zeros((3, 1), int))
    np.testing.assert_array_equal(fc.risk(10), [[0, 1, 1, 1], [0, 0, 0, 0], [0, 0, 0, 1]])
    np.testing.assert_array_equal(fc.first_alarm(np.array([12, 12, 9]), 10, 0.5), [3, -1, -1])  # the third's
    # alarm would come at frame 9, past its 9 frames


def test_grid_alarms_take_the_first_flag_inside_the_trajectory():
    grid = np.array([0, 3, 6, 9])
    flag = np.array([[False, True, True, False], [False, False, False, True], [False] * 4])
    np.testing.assert_array_equal(grid_alarms(flag, grid, np.array([10, 8, 10])), [3, -1, -1])  # the second's
    # flag at frame 9 lies past its 8 frames


def test_readings_are_set_or_drawn_around_and_bad_ones_refused(default_cfg):
    truth = np.tile(np.array([0.5, 1.0, 1, 1, 1, 0.1, 0.0, -0.1]), (3, 1))
    prior = np.zeros((3, 4, 8))
    exact = reading_params(prior, truth, ("mass", "com"))
    np.testing.assert_array_equal(exact[..., 1], 1.0)
    np.testing.assert_array_equal(exact[..., 0], 0.0)  # friction not read: the prior's
    np.testing.assert_array_equal(exact[..., 5:], np.broadcast_to(truth[:, None, 5:], (3, 4, 3)))
    drawn = reading_params(prior, truth, ("mass",), error=0.1, spread=True, key=jax.random.key(0))
    assert np.std(drawn[..., 1]) > 0.02 and abs(np.mean(drawn[..., 1]) - 1.0) < 0.15
    with pytest.raises(ValueError, match="needs a key"):
        reading_params(prior, truth, ("mass",), spread=True)
    with pytest.raises(ValueError, match="unknown constants"):
        reading_params(prior, truth, ("colour",))


@pytest.mark.parametrize("change, says", [
    ({"stride": 45}, "twin.stride"), ({"particles": 0}, "twin.particles"), ({"velocity": "psychic"}, "twin.velocity"),
    ({"sigma_mm": 0.0}, "twin.sigma_mm"), ({"gains": StateGains(pose_gain=0.0)}, "pose_gain and turn_gain"),
    ({"gains": StateGains(velocity_gain=1.5)}, "twin.gains.velocity_gain"), ({"known": ("colour",)}, "twin.known"),
    ({"shrink": 1.0}, "twin.shrink"), ({"sights": 4}, "twin.sights"), ({"sights": 0}, "twin.sights"),
])
def test_bad_twin_settings_are_refused(change, says):
    with pytest.raises(ConfigError, match=says):
        TwinConfig(**change)


def test_forecast_refuses_inputs_of_other_sizes(default_cfg, native_sim, case):
    scn, sub, seen, _, length, _ = case
    readings = true_params(default_cfg, scn)
    with pytest.raises(ValueError, match="length must be"):
        forecast(native_sim, scn, seen, length[:2], readings, EXACT, jax.random.key(0))
    with pytest.raises(ValueError, match="readings must be"):
        forecast(native_sim, scn, seen, length, readings[:, :5], EXACT, jax.random.key(0))


def test_simulated_robot_sees_with_its_errors_and_reads_each_constant_once(default_cfg, case):
    """Sights: the place moved horizontally only (by about its error), the orientation turned by about the tilt
    error; readings: the mass off by about its relative error, the inertia not read."""
    scn, sub, _, _, _, _ = case
    seen, readings = simulated_robot(default_cfg, scn, sub, TwinConfig(known_error=0.05), jax.random.key(3),
                                     place_mm=1.4, tilt_deg=2.0)
    moved = np.asarray(seen.object_pos, np.float64) - np.asarray(sub.object_pos, np.float64)
    assert np.abs(moved[..., 2]).max() < 1e-6
    assert 1.0e-3 < np.std(moved[..., :2]) < 1.8e-3
    dot = np.abs(np.sum(np.asarray(seen.object_quat, np.float64) * np.asarray(sub.object_quat, np.float64), -1))
    angle = np.degrees(2 * np.arccos(np.clip(dot, 0, 1)))
    assert 1.5 < np.median(angle) < 3.5  # two 2-degree draws: a Rayleigh of median 2.35 degrees
    truth = true_params(default_cfg, scn)
    assert 0.0 < np.std(readings[:, 1] / truth[:, 1] - 1) < 0.12
    np.testing.assert_array_equal(readings[:, 2:5], truth[:, 2:5])


@pytest.fixture(scope="module")
def tiny_labelled(tmp_path_factory):
    """12 labelled scenarios (6 / 3 / 3 in train / val / test), C MuJoCo."""
    from prefail_jax.labeling import DatasetConfig, LabelConfig, generate_dataset

    data, _ = generate_dataset(tmp_path_factory.mktemp("twin") / "tiny",
                               DatasetConfig(num_trajectories=12, box_fraction=0.25, seed=5, shard_size=12,
                                             split=(0.5, 0.25, 0.25)), LabelConfig(), progress=False)
    return data


def test_evaluate_twin_picks_on_val_and_scores_test(tiny_labelled, tmp_path, capsys):
    """``evaluate.py --twin`` on a tiny labelled dataset: the rule of the best validation precision is scored
    on test, every trajectory counted once, ``twin.md`` and ``twin.json`` written; a pick on the scored split is
    refused."""
    import json

    from prefail_jax.evaluation.twin import evaluate_twin
    import evaluate

    data = tiny_labelled
    twin = TwinConfig(particles=2, look=15)
    result = evaluate_twin(data, twin, jax.random.key(0), limit=2, progress=False)
    on_val = result["rules"]["val"]
    assert result["picked"] == on_val[result["rule"]]
    assert all((r["precision"], r["accuracy"]) <= (result["picked"]["precision"], result["picked"]["accuracy"])
               for r in on_val.values() if r["precision"] == r["precision"])
    counts = [sum(r[c] for c in ("TP", "TN", "FN", "FP-1", "FP-2")) for r in result["rules"]["test"].values()]
    assert counts == [min(2, data.split("test").size)] * len(counts) and result["differ"] == {"val": 0, "test": 0}
    with pytest.raises(ValueError, match="picked on one split"):
        evaluate_twin(data, twin, jax.random.key(0), pick="test", limit=2)
    # The paper's rule, fixed: only test simulated, with the same draws, so its figures are the picked run's row.
    fixed = evaluate_twin(data, twin, jax.random.key(0), pick=None, limit=2, progress=False)
    assert fixed["rule"] == paper_rule(15) == "within 15, share >= 0.5" and fixed["picked"] is None
    assert list(fixed["rules"]) == ["test"]
    np.testing.assert_equal(fixed["overall"], result["rules"]["test"][paper_rule(15)])  # NaN where no failure
    assert evaluate.main(["--twin", "--dataset", str(data.path), "--limit", "1", "--particles", "2",
                          "--set", "twin.sights=3", "twin.sigma_mm=3.5", "--out", str(tmp_path / "tw"),
                          "--no-progress"]) == 0
    assert "rule picked on val" in (tmp_path / "tw" / "twin.md").read_text()
    assert evaluate.main(["--twin", "--dataset", str(data.path), "--limit", "1", "--particles", "2",
                          "--rule", "paper", "--out", str(tmp_path / "tp"), "--no-progress"]) == 0
    assert "the paper's rule (no split picks it): within 45, share >= 0.5" in (tmp_path / "tp" / "twin.md").read_text()
    config = json.loads((tmp_path / "tw" / "twin.json").read_text())["config"]
    assert (config["particles"], config["sights"], config["sigma_mm"]) == (2, 3, 3.5)
    capsys.readouterr()
    assert evaluate.main(["--twin", "--dataset", str(data.path), "--set", "twin.sights=4"]) == 2
    assert "twin.sights" in capsys.readouterr().err


def test_train_py_scores_the_twin_once_per_config(tiny_labelled, tmp_path, monkeypatch):
    """train.py's twin stage: the paper's rule on test with key 0, what ``evaluate_twin(pick=None)`` gives; written
    to the run and reused by a resumed run of the same config, scored again for another; ``--set twin.*`` parted
    from the run's overrides, a bad one refused before any work."""
    import importlib.util
    import json
    from pathlib import Path

    from prefail_jax.evaluation.twin import evaluate_twin
    from prefail_jax.predictor import to_json

    spec = importlib.util.spec_from_file_location("train_cli", Path(__file__).resolve().parents[1] / "train.py")
    train = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(train)
    data, run = tiny_labelled, tmp_path / "run"
    result, text = train.score_twin(data, run, TwinConfig(particles=2, look=15), progress=False)
    again = evaluate_twin(data, TwinConfig(particles=2, look=15), jax.random.key(0), None, progress=False)
    np.testing.assert_equal(result["overall"], again["overall"])
    assert result["rule"] == "within 15, share >= 0.5" and "the paper's rule" in (run / "twin.md").read_text()
    calls = []
    monkeypatch.setattr(train, "evaluate_twin", lambda *a, **k: calls.append(a) or again)
    reused, text_again = train.score_twin(data, run, TwinConfig(particles=2, look=15), progress=False)
    assert calls == [] and text_again == text and reused["rule"] == result["rule"]
    train.score_twin(data, run, TwinConfig(particles=3, look=15), progress=False)
    assert len(calls) == 1 and calls[0][1].particles == 3
    import evaluate  # evaluate.py's paper rule writes what the stage reuses

    assert evaluate.main(["--twin", "--dataset", str(data.path), "--particles", "2", "--rule", "paper", "--set",
                          "twin.look=15", "--out", str(tmp_path / "ev"), "--no-progress"]) == 0
    reused, _ = train.score_twin(data, tmp_path / "ev", TwinConfig(particles=2, look=15), progress=False)
    assert len(calls) == 1 and reused["overall"] == json.loads(to_json(result["overall"]))
    assert train.split_twin(["model.window=3", " twin.members=2"]) == (["model.window=3"], [" twin.members=2"])
    assert train.main(["--dataset", str(data.path), "--run", str(tmp_path / "bad"), "--set", "twin.sights=9"]) == 2
    assert not (tmp_path / "bad").exists()


def test_twin_config_takes_overrides_and_keeps_its_gains():
    gains = StateGains(pose_gain=0.5, velocity_gain=0.2)
    cfg = dataclasses.replace(TwinConfig(particles=8), gains=gains).with_overrides(
        ["twin.sights=3", "twin.known=[\"mass\"]", "twin.sigma_mm=3.5"])
    assert (cfg.particles, cfg.sights, cfg.known, cfg.sigma_mm, cfg.gains) == (8, 3, ("mass",), 3.5, gains)
    assert TwinConfig().with_overrides({"twin.look": 60}).look == 60
    for bad, says in ((["twin.colour=1"], "unknown field 'colour'"), (["model.window=3"], "unknown section"),
                      (["twin.stride=2", "twin.sights=3"], "twin.sights")):
        with pytest.raises(ConfigError, match=says):
            TwinConfig().with_overrides(bad)
