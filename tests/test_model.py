"""Risk network: shapes, jit, ablation switches; sampler balance and noise; a tiny training run that
learns and resumes identically; clear errors on bad input."""

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import make_synthetic_dataset

from prefail_jax.perception.features import Features, load_features, motion_reference
from prefail_jax.labeling.dataset import DatasetError, load_dataset
from prefail_jax.model.config import ConfigError, ModelConfig, RunConfig
from prefail_jax.model.data import BalancedSampler, WindowSource
from prefail_jax.model.network import RiskNet, init_variables, input_shapes
from prefail_jax.evaluation import fit_validated

TINY = ["model.cnn_width=8", "model.image_features=16", "model.motion_features=16", "model.state_features=16",
        "model.fusion_width=32", "train.batch_size=16", "train.steps_per_chunk=4", "train.warmup_steps=2"]


def random_window(cfg, size, batch, key):
    out = {}
    for i, (name, (shape, dtype)) in enumerate(input_shapes(cfg, size).items()):
        k = jax.random.fold_in(key, i)
        if dtype == jnp.uint8:
            out[name] = jax.random.randint(k, (batch,) + shape, 0, 256).astype(jnp.uint8)
        else:
            out[name] = jax.random.uniform(k, (batch,) + shape)
    return out


@pytest.mark.parametrize("backbone", ["small", "resnet18"])
def test_network_shapes_and_jit(backbone):
    cfg = ModelConfig(backbone=backbone, cnn_width=8, image_features=16)
    variables = init_variables(cfg, 32, jax.random.key(0))
    window = random_window(cfg, 32, 3, jax.random.key(1))
    logit = RiskNet(cfg).apply(variables, window)
    assert logit.shape == (3,) and logit.dtype == jnp.float32
    jitted = jax.jit(lambda v, w: RiskNet(cfg).apply(v, w))(variables, window)
    np.testing.assert_allclose(np.asarray(jitted), np.asarray(logit), rtol=1e-4, atol=1e-5)
    assert set(variables) == {"params", "norm"}


INPUT_NAMES = ("images", "motion", "past_risk", "ee_pos", "joint_pos", "joint_vel")


@pytest.mark.parametrize("off", INPUT_NAMES)
def test_ablation_switch_removes_the_input(off):
    cfg = ModelConfig(cnn_width=8, image_features=16).without(off)
    on = ModelConfig(cnn_width=8, image_features=16)
    full = random_window(on, 16, 4, jax.random.key(2))
    changed = dict(full)
    changed[off] = (255 - full[off]) if off == "images" else full[off] + 3.0
    # Perturb the other inputs' normalisation away from identity so every branch matters.
    v_off = init_variables(cfg, 16, jax.random.key(3))
    out_a = RiskNet(cfg).apply(v_off, {k: full[k] for k in input_shapes(cfg, 16)})
    out_b = RiskNet(cfg).apply(v_off, {k: changed[k] for k in input_shapes(cfg, 16)})
    assert off not in input_shapes(cfg, 16)
    np.testing.assert_array_equal(np.asarray(out_a), np.asarray(out_b))
    # With the input on, the same perturbation moves the output.
    v_on = init_variables(on, 16, jax.random.key(3))
    d = RiskNet(on).apply(v_on, full) - RiskNet(on).apply(v_on, changed)
    assert float(jnp.max(jnp.abs(d))) > 1e-4


def test_config_validation_and_overrides():
    cfg = RunConfig().with_overrides(["train.epochs=2", "model.backbone=resnet18",
                                      'model.inputs=["motion", "past_risk", "joint_vel"]'])
    assert cfg.train.epochs == 2 and cfg.model.backbone == "resnet18" and not cfg.model.use_images
    assert RunConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ConfigError, match="backbone"):
        RunConfig().with_overrides(["model.backbone=vgg"])
    with pytest.raises(ConfigError, match="alpha"):
        RunConfig().with_overrides(["train.alpha=1.5"])
    with pytest.raises(ConfigError, match="ema"):
        RunConfig().with_overrides(["train.ema=1"])  # an average that never moves
    with pytest.raises(ConfigError, match="unknown field"):
        RunConfig().with_overrides(["train.epoch=2"])
    with pytest.raises(ConfigError, match="empty"):
        RunConfig().with_overrides(["model.inputs=[]"])


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    return make_synthetic_dataset(tmp_path_factory.mktemp("data") / "synthetic")


def test_sampler_balance_and_training_only_noise(synthetic):
    data, features = load_dataset(synthetic), load_features(synthetic)
    cfg = ModelConfig()
    src = WindowSource.build(data, features, cfg, "train")
    assert 0.05 < src.high.mean() < 0.4  # the split itself is unbalanced
    sampler = BalancedSampler(src, 64, 0.5, noise=0.1, seed=0)
    shares = [np.mean(src.targets(sampler.indices(s))[0] >= 0.5) for s in range(20)]
    assert np.mean(shares) == pytest.approx(0.5, abs=0.02)
    window, risk, label = sampler.batch(3)
    clean = src.window(sampler.indices(3))
    assert np.abs(window["past_risk"] - clean["past_risk"]).mean() > 0.03  # noise in training batches
    np.testing.assert_array_equal(window["motion"], clean["motion"])
    # Ground-truth past risks of a window are the labels of the previous m - 1 frames.
    last = sampler.indices(3)
    np.testing.assert_allclose(clean["past_risk"][:, -1], np.asarray(data.frames["risk"])[last - 1])
    np.testing.assert_array_equal(label, np.asarray(data.frames["label"])[last])
    # Same step, same batch (resumable); other step, other batch.
    np.testing.assert_array_equal(sampler.batch(3)[0]["past_risk"], window["past_risk"])
    assert not np.array_equal(sampler.indices(4), sampler.indices(3))


def test_training_learns_and_resumes_identically(synthetic, tmp_path):
    cfg = RunConfig().with_overrides(TINY + ["train.epochs=4"])
    full = fit_validated(synthetic, tmp_path / "full", cfg, progress=False)
    losses = [json.loads(line)["loss"] for line in open(tmp_path / "full" / "metrics.jsonl")
              if '"train"' in line]
    assert np.mean(losses[-4:]) < 0.5 * np.mean(losses[:2])
    # Interrupted after 1.5 epochs, then resumed: the same final parameters and validation history.
    steps = full["steps_per_epoch"]
    fit_validated(synthetic, tmp_path / "resumed", cfg, progress=False, stop_after_steps=steps + steps // 2)
    resumed = fit_validated(synthetic, tmp_path / "resumed", cfg, progress=False)
    assert resumed["steps"] == full["steps"]
    assert [h["accuracy"] for h in resumed["history"]] == [h["accuracy"] for h in full["history"]]
    from prefail_jax.predictor import load_checkpoint

    a = load_checkpoint(tmp_path / "full", "latest").variables
    b = load_checkpoint(tmp_path / "resumed", "latest").variables
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)
    # A different config cannot resume this run.
    with pytest.raises(ConfigError, match="differs"):
        fit_validated(synthetic, tmp_path / "full", cfg.with_overrides(["train.alpha=0.9"]), progress=False)
    # A run record written before a config field existed resumes as one with the field at its default.
    record = json.loads((tmp_path / "full" / "config.json").read_text())
    del record["config"]["train"]["ema"]
    (tmp_path / "full" / "config.json").write_text(json.dumps(record))
    assert fit_validated(synthetic, tmp_path / "full", cfg, progress=False)["steps"] == full["steps"]
    # Nor can features re-extracted at another motion reference.
    feats = load_features(synthetic)
    other = "origin" if motion_reference(feats.manifest) == "centroid" else "centroid"
    moved = Features(dict(feats), {**feats.manifest, "reference": other})
    with pytest.raises(ConfigError, match=r"differs from this one in \['features'\]"):
        fit_validated(synthetic, tmp_path / "full", cfg, features=moved, progress=False)


def test_parameter_average_known_answer():
    from prefail_jax.model.training import average

    ema, params = {"w": jnp.array([1.0, 2.0])}, {"w": jnp.array([3.0, 6.0])}
    # Step 0: the decay ramps to 1/10, the average is 0.9 of the new parameters.
    np.testing.assert_allclose(average(ema, params, 0, 0.99)["w"], [2.8, 5.6], rtol=1e-6)
    # Late steps: the configured decay.
    np.testing.assert_allclose(average(ema, params, 10_000, 0.99)["w"], [1.02, 2.04], rtol=1e-6)


def test_averaged_parameters_are_what_the_checkpoint_serves_and_resume_identically(synthetic, tmp_path):
    import orbax.checkpoint as ocp

    from prefail_jax.model.checkpoint import managers
    from prefail_jax.predictor import load_checkpoint

    cfg = RunConfig().with_overrides(TINY + ["train.epochs=2", "train.steps_per_epoch=8", "train.ema=0.9"])
    fit_validated(synthetic, tmp_path / "full", cfg, progress=False)
    fit_validated(synthetic, tmp_path / "resumed", cfg, progress=False, stop_after_steps=12)
    fit_validated(synthetic, tmp_path / "resumed", cfg, progress=False)
    latest, best = managers(tmp_path / "full")
    step = latest.latest_step()
    state = latest.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore()))["state"]
    latest.close(), best.close()
    served = load_checkpoint(tmp_path / "full", "latest").variables["params"]
    resumed = load_checkpoint(tmp_path / "resumed", "latest").variables["params"]
    moved = 0.0
    for avg, raw, srv, res in zip(jax.tree.leaves(state["ema"]), jax.tree.leaves(state["params"]),
                                  jax.tree.leaves(served), jax.tree.leaves(resumed)):
        np.testing.assert_array_equal(np.asarray(srv), np.asarray(avg))  # the predictor gets the average
        np.testing.assert_allclose(np.asarray(res), np.asarray(avg), rtol=1e-5, atol=1e-6)
        moved = max(moved, float(np.abs(np.asarray(avg) - np.asarray(raw)).max()))
    assert moved > 1e-4  # the average is not the raw parameters


def test_bad_inputs_raise_clear_errors(synthetic, tmp_path):
    bare = tmp_path / "bare"
    shutil.copytree(synthetic, bare)
    shutil.rmtree(bare / "features")
    with pytest.raises(DatasetError, match="no features"):
        fit_validated(bare, tmp_path / "run", RunConfig().with_overrides(TINY), progress=False)
    # Features without images for a model that reads images.
    shutil.copytree(synthetic / "features", bare / "features")
    manifest = json.loads((bare / "features" / "manifest.json").read_text())
    del manifest["arrays"]["images"]
    (bare / "features" / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="lack"):
        fit_validated(bare, tmp_path / "run2", RunConfig().with_overrides(TINY), progress=False)
    # Features without their manifest (a plain dict): the model reads the image size from it.
    from prefail_jax.model.training import fit
    with pytest.raises(TypeError, match="manifest"):
        fit(load_dataset(synthetic), tmp_path / "run4", RunConfig().with_overrides(TINY),
            features=dict(load_features(synthetic)), validate=lambda variables: {}, progress=False)
    # NaN in an input the network reads.
    nan = tmp_path / "nan"
    shutil.copytree(synthetic, nan)
    motion = np.load(nan / "features" / "motion.npy")
    motion[5, 2] = np.nan
    np.save(nan / "features" / "motion.npy", motion)
    with pytest.raises(DatasetError, match="non-finite"):
        fit_validated(nan, tmp_path / "run3", RunConfig().with_overrides(TINY), progress=False)


def test_relative_run_directory_checkpoints(synthetic, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = RunConfig().with_overrides(TINY + ["train.epochs=1", "train.steps_per_epoch=4"])
    fit_validated(synthetic, "runs/relative", cfg, progress=False)
    from prefail_jax.predictor import load_checkpoint

    ckpt = load_checkpoint("runs/relative")
    assert ckpt.step == 4 and ckpt.model.state_inputs == ("ee_pos", "joint_pos", "joint_vel")
    # A schema whose rows moved since training would feed the network scrambled inputs: refused by name.
    import prefail_jax.model.inputs as inputs

    names = list(inputs.SCHEMA)
    i, j = names.index("ee_pos"), names.index("joint_pos")
    names[i], names[j] = names[j], names[i]
    monkeypatch.setattr(inputs, "SCHEMA", {n: inputs.SCHEMA[n] for n in names})
    with pytest.raises(ConfigError, match="rows moved"):
        load_checkpoint("runs/relative")


NO_IMAGES = 'model.inputs=["motion", "ee_pos", "joint_pos", "joint_vel", "past_risk"]'


def test_device_batches_are_balanced_and_training_resumes_identically(synthetic, tmp_path):
    """The on-device sampler: a ``high_risk_fraction`` share of high-risk windows, past risks noisy but in
    [0, 1], the same batch for the same key; a run on it learns and resumes exactly as the host path does."""
    from prefail_jax.model.device_data import device_batch, to_device

    cfg = RunConfig().with_overrides(TINY + ["train.epochs=4", "train.device_data=on", "train.batch_size=64"])
    data = load_dataset(synthetic, check_finite=False)
    source = WindowSource.build(data, load_features(data), cfg.model, "train")
    dev = to_device(source)
    window, risk, label = device_batch(dev, jax.random.key(1), cfg.model, cfg.train)
    assert window["images"].shape == (64, 5, 2, 16, 16, 3) and window["images"].dtype == jnp.uint8
    assert np.asarray(risk[:32] >= 0.5).all() and np.asarray(risk[32:] < 0.5).all()
    np.testing.assert_array_equal(np.asarray(label), np.asarray(risk > 0.5).astype(np.float32))
    past = np.asarray(window["past_risk"])
    assert past.shape == (64, 4) and past.min() >= 0.0 and past.max() <= 1.0
    again = device_batch(dev, jax.random.key(1), cfg.model, cfg.train)
    np.testing.assert_array_equal(np.asarray(again[1]), np.asarray(risk))

    cfg = cfg.with_overrides([NO_IMAGES])  # training itself: an image-free model keeps the test fast
    full = fit_validated(synthetic, tmp_path / "full", cfg, progress=False)
    losses = [json.loads(line)["loss"] for line in open(tmp_path / "full" / "metrics.jsonl") if '"train"' in line]
    assert np.mean(losses[-4:]) < 0.5 * np.mean(losses[:2])
    steps = full["steps_per_epoch"]
    fit_validated(synthetic, tmp_path / "resumed", cfg, progress=False, stop_after_steps=steps + steps // 2)
    resumed = fit_validated(synthetic, tmp_path / "resumed", cfg, progress=False)
    assert [h["accuracy"] for h in resumed["history"]] == [h["accuracy"] for h in full["history"]]
    from prefail_jax.predictor import load_checkpoint

    a = load_checkpoint(tmp_path / "full", "latest").variables
    b = load_checkpoint(tmp_path / "resumed", "latest").variables
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)


class _Killed(BaseException):
    """An abrupt stop (like SIGKILL: no handler runs) injected inside the epoch-end saves."""


KILL_CFG = TINY + ["train.epochs=3", "train.alpha=0.9", NO_IMAGES]


@pytest.fixture(scope="module")
def uninterrupted(synthetic, tmp_path_factory):
    run = tmp_path_factory.mktemp("uninterrupted") / "full"
    return run, fit_validated(synthetic, run, RunConfig().with_overrides(KILL_CFG), progress=False)


@pytest.mark.parametrize("second", [False, True])
def test_run_killed_inside_the_epoch_end_saves_ends_as_an_uninterrupted_one(synthetic, uninterrupted, tmp_path,
                                                                            monkeypatch, second):
    """Killed before the first or the second of the two saves that end the best epoch."""
    from prefail_jax.model import checkpoint
    from prefail_jax.predictor import load_checkpoint

    cfg = RunConfig().with_overrides(KILL_CFG)
    full_dir, full = uninterrupted
    scores = [h["score"] for h in full["history"]]
    best_epoch = int(np.argmax(scores)) + 1  # the manager keeps the first maximum
    kill_at = 2 * best_epoch - 1 + int(second)  # two saves per epoch
    real_save, calls = checkpoint.save, {"n": 0}

    def save_or_die(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == kill_at:
            raise _Killed()
        return real_save(*args, **kwargs)

    monkeypatch.setattr(checkpoint, "save", save_or_die)
    with pytest.raises(_Killed):
        fit_validated(synthetic, tmp_path / "killed", cfg, progress=False)
    monkeypatch.setattr(checkpoint, "save", real_save)
    resumed = fit_validated(synthetic, tmp_path / "killed", cfg, progress=False)
    assert [h["score"] for h in resumed["history"]] == [h["score"] for h in full["history"]]
    a, b = load_checkpoint(full_dir, "best"), load_checkpoint(tmp_path / "killed", "best")
    assert a.step == b.step
    for x, y in zip(jax.tree.leaves(a.variables), jax.tree.leaves(b.variables)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)


def test_an_input_of_your_own_registers_trains_and_loads(synthetic, tmp_path):
    """``inputs.register`` + ``add_features``: a user's own per-frame array becomes an input of the state
    branch; the network standardises it with the training split's statistics and a checkpoint reads it
    back. Bad registrations and arrays are refused with the reason."""
    import prefail_jax.model.inputs as inputs

    try:
        _own_input(inputs, synthetic, tmp_path)
    finally:  # the registration stays in this test
        inputs.SCHEMA.pop("grip", None)


def _own_input(inputs, synthetic, tmp_path):
    from prefail_jax.perception.features import add_features
    from prefail_jax.predictor import load_checkpoint

    inputs.register(inputs.InputSpec("grip", "features", (2,), "float32", "state", "gripper force (N), 2 pads"))
    assert inputs.numeric()[-1] == "grip" and ModelConfig(inputs=("grip", "joint_vel")).state_inputs == ("joint_vel", "grip")
    with pytest.raises(ValueError, match="already"):
        inputs.register(inputs.SCHEMA["grip"])
    with pytest.raises(ValueError, match="float32 array"):
        inputs.register(inputs.InputSpec("cam", "features", (4,), "uint8", "image", ""))
    data_dir = tmp_path / "own"
    shutil.copytree(synthetic, data_dir)
    data = load_dataset(data_dir)
    grip = np.random.default_rng(0).normal([3.0, -1.0], [2.0, 0.5], (data.num_frames, 2)).astype(np.float32)
    with pytest.raises(DatasetError, match="one row per frame"):
        add_features(data, {"grip": grip, "short": grip[1:]})
    assert not (data_dir / "features" / "grip.npy").exists()  # checked before anything is written
    features = add_features(data, {"grip": grip})
    with pytest.raises(DatasetError, match="exists"):
        add_features(data, {"grip": grip})
    np.testing.assert_array_equal(features["grip"], grip)
    cfg = RunConfig().with_overrides(TINY + ['model.inputs=["grip", "joint_vel"]', "train.epochs=1",
                                             "train.steps_per_epoch=4"])
    fit_validated(data, tmp_path / "run", cfg, features, progress=False)
    norm = load_checkpoint(tmp_path / "run").variables["norm"]
    train = np.concatenate([grip[data.offsets[i]:data.offsets[i + 1]] for i in data.split("train")])
    np.testing.assert_allclose(norm["grip_mean"], train.mean(0), atol=0.05)
    np.testing.assert_allclose(norm["grip_std"], train.std(0), rtol=0.05)
