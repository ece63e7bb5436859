import math

import jax
import numpy as np
import pytest

from prefail_jax.sim import ConfigError, SimConfig, sample_scenarios, validate_scenarios


def test_default_config_is_valid_and_round_trips():
    cfg = SimConfig()
    assert SimConfig.from_dict(cfg.to_dict()) == cfg
    assert 0.001 <= cfg.physics.timestep <= 0.002
    assert cfg.physics.num_frames == 150


@pytest.mark.parametrize("overrides, field", [
    ({"object.mass": [-1.0, 1.0]}, "object.mass"),
    ({"panel.friction": [0.01, 0.5]}, "panel.friction"),
    ({"object.friction": [0.04, 0.5]}, "object.friction"),
    ({"trajectory.speed_frac": [0.5, 1.2]}, "trajectory.speed_frac"),
    ({"panel.tilt_speed_dps": [10.0, 200.0]}, "panel.tilt_speed_dps"),
    ({"physics.substeps": 5}, "physics.substeps"),
    ({"physics.contact_timeconst": 0.001}, "physics.contact_timeconst"),
    ({"estop.ramp_s": 0.05}, "estop.ramp_s"),
    ({"object.families": ["box", "torus"]}, "object.families"),
    ({"trajectory.accel": [5.0, 1.0]}, "trajectory.accel"),
])
def test_out_of_range_values_name_the_field(overrides, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        SimConfig().with_overrides(overrides)


def test_unknown_keys_are_rejected():
    with pytest.raises(ConfigError, match="unknown field"):
        SimConfig().with_overrides(["physics.timestepp=0.002"])
    with pytest.raises(ConfigError, match="unknown section"):
        SimConfig.from_dict({"phisics": {}})
    with pytest.raises(ConfigError, match=r"unknown field\(s\) \['bogus'\]"):
        SimConfig.from_dict({"panel": {"bogus": 1}})


def test_sampling_is_deterministic_and_within_ranges():
    cfg = SimConfig()
    a = sample_scenarios(jax.random.key(3), cfg, 64)
    b = sample_scenarios(jax.random.key(3), cfg, 64)
    c = sample_scenarios(jax.random.key(4), cfg, 64)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert not np.array_equal(np.asarray(a.object_mass), np.asarray(c.object_mass))
    validate_scenarios(a, cfg)
    assert np.all((a.object_mass >= cfg.object.mass[0]) & (a.object_mass <= cfg.object.mass[1]))
    assert np.all(a.speed <= math.pi + 1e-6)
    np.testing.assert_allclose(a.object_rgb, 1.0 - a.panel_rgb, atol=1e-6)
    assert np.all(np.abs(a.tilt_angle) <= math.radians(cfg.panel.tilt_deg[1]) + 1e-6)
    # The object's footprint stays on the panel.
    reach = np.abs(np.asarray(a.object_xy)) + np.linalg.norm(np.asarray(a.object_half_size)[:, :2], axis=1,
                                                              keepdims=True)
    assert np.all(reach <= np.asarray(a.panel_half_size) + 1e-6)
    # Waypoints keep the carrier level up to the configured perturbation.
    wp = np.asarray(a.waypoints)
    level = wp[..., 1] + wp[..., 2] + wp[..., 3] + math.pi / 2
    assert np.all(np.abs(level) <= cfg.trajectory.level_perturbation[1] + 1e-5)


def test_every_family_is_sampled():
    cfg = SimConfig()
    scn = sample_scenarios(jax.random.key(0), cfg, 600)
    counts = np.bincount(np.asarray(scn.bucket), minlength=len(cfg.object.families))
    assert np.all(counts > 0)
    assert abs(counts[0] / 600 - cfg.object.box_fraction) < 0.05


def test_bad_scenarios_get_clear_errors():
    cfg = SimConfig()
    scn = jax.tree.map(np.asarray, sample_scenarios(jax.random.key(0), cfg, 4))
    with pytest.raises(ValueError, match="object_mass: must be positive"):
        validate_scenarios(scn.replace(object_mass=-scn.object_mass), cfg)
    with pytest.raises(ValueError, match="panel_friction"):
        validate_scenarios(scn.replace(panel_friction=np.full(4, 0.01, np.float32)), cfg)
    with pytest.raises(ValueError, match="speed"):
        validate_scenarios(scn.replace(speed=np.full(4, 4.0, np.float32)), cfg)
    with pytest.raises(ValueError, match=r"object_com: expected shape \(4, 3\)"):
        validate_scenarios(scn.replace(object_com=scn.object_com[:3]), cfg)
    with pytest.raises(ValueError, match="NaN"):
        validate_scenarios(scn.replace(accel=np.full(4, np.nan, np.float32)), cfg)


def test_with_families_keeps_the_box_share_consistent():
    cfg = SimConfig()
    assert cfg.with_families(["box"]).object.box_fraction == 1.0
    assert cfg.with_families(["wedge", "cylinder"]).object.box_fraction == 0.0
    mixed = cfg.with_families(["box", "wedge"])
    assert mixed.object.families == ("box", "wedge")
    assert mixed.object.box_fraction == cfg.object.box_fraction


def test_one_config_kit_serves_every_config():
    """One error class everywhere (train.py catches one), overrides parsed the same way, every config
    validated when built."""
    from prefail_jax import configkit
    from prefail_jax.evaluation.closed_loop import LoopConfig
    from prefail_jax.ingest import IngestConfig
    from prefail_jax.labeling.config import LabelConfig
    from prefail_jax.model.config import ModelConfig, RunConfig, TrainConfig

    assert configkit.split_override("train.epochs=3") == ("train.epochs", 3)
    assert configkit.split_override('model.inputs=["motion"]') == ("model.inputs", ["motion"])
    assert configkit.split_override("x.y=True") == ("x.y", True) and configkit.split_override("x.y=abc") == ("x.y", "abc")
    for build, field in ((lambda: ModelConfig(window=1), "model.window"), (lambda: TrainConfig(alpha=2.0), "train.alpha"),
                         (lambda: LabelConfig(k=0), "label.k"), (lambda: LoopConfig(min_speed=2.0), "loop.min_speed"),
                         (lambda: LabelConfig(mixed="yes"), "label.mixed"), (lambda: LabelConfig(unroll=0), "label.unroll"),
                         (lambda: LabelConfig(rollout_exit=1), "label.rollout_exit"),
                         (lambda: LabelConfig(concurrent="no"), "label.concurrent"),
                         (lambda: LabelConfig(autotune=0), "label.autotune"),
                         (lambda: IngestConfig(image_size=4), "ingest.image_size"),
                         (lambda: SimConfig().with_overrides(["physics.horizon_s=0"]), "physics.horizon_s")):
        with pytest.raises(configkit.ConfigError, match=field.replace(".", r"\.")):
            build()
    cfg = RunConfig().with_overrides(["train.epochs=2", 'model.inputs=["motion", "past_risk"]'])
    assert cfg.model.inputs == ("motion", "past_risk") and RunConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(configkit.ConfigError, match="unknown section"):
        RunConfig.from_dict({"modle": {}})


def test_warp_buckets_at_once_are_refused_on_a_gpu_only():
    """``label.concurrent`` with MuJoCo Warp aborted the process on a GPU: ``check_launch`` refuses that one
    launch with the field's name and lets every other pairing through (the CPU runs it)."""
    from prefail_jax import configkit
    from prefail_jax.labeling.config import LabelConfig
    from prefail_jax.labeling.labeler import check_launch

    assert LabelConfig().concurrent is False  # one loop after another: the faster at six buckets (H100)
    with pytest.raises(configkit.ConfigError, match=r"label\.concurrent"):
        check_launch(LabelConfig(concurrent=True), "warp", "gpu")
    for cfg, impl, platform in ((LabelConfig(concurrent=True), "warp", "cpu"), (LabelConfig(concurrent=True), "jax", "gpu"),
                                (LabelConfig(), "warp", "gpu")):
        assert check_launch(cfg, impl, platform) is None


def test_label_depth_defaults_to_where_the_search_runs():
    """``label.depth`` None: 2 levels a round on the device labeller (latency-bound), 1 for the host
    search (work-bound); a set depth holds for both; out of range is refused."""
    from prefail_jax import configkit
    from prefail_jax.labeling.config import DEVICE_DEPTH, LabelConfig

    assert DEVICE_DEPTH == 2
    assert (LabelConfig().search_depth(on_device=True), LabelConfig().search_depth(on_device=False)) == (2, 1)
    assert {LabelConfig(depth=3).search_depth(on_device=d) for d in (True, False)} == {3}
    for bad in (0, 7, 1.5):
        with pytest.raises(configkit.ConfigError, match=r"label\.depth"):
            LabelConfig(depth=bad)
