"""Shared fixtures: small configs and compiled simulators, built once per session."""

import jax
import pytest

from prefail_jax.sim import SimConfig, Simulator, sample_scenarios


def box_config(**overrides) -> SimConfig:
    """Boxes only: one shape bucket, so MJX compiles once."""
    return SimConfig().with_families(["box"]).with_overrides(overrides)


@pytest.fixture(scope="session")
def default_cfg() -> SimConfig:
    return SimConfig()


@pytest.fixture(scope="session")
def native_sim(default_cfg) -> Simulator:
    return Simulator(default_cfg, "native")


@pytest.fixture(scope="session")
def native_batch(default_cfg, native_sim):
    """24 mixed-family scenarios simulated natively over the default 5 s horizon."""
    scn = sample_scenarios(jax.random.key(11), default_cfg, 24)
    return scn, native_sim.rollout(scn)


def make_synthetic_dataset(path, n: int = 40, length: int = 24, image_size: int = 16, seed: int = 0):
    """A tiny labelled dataset with features whose failures announce themselves: the relative motion
    (and a bright patch in the top image) grows from a few frames before t_stop on. Written with the
    real dataset and features formats, so loading, training and evaluation run on it unchanged."""
    import json

    import numpy as np

    from prefail_jax.labeling.curves import risk_curve
    from prefail_jax.labeling.dataset import stratified_split, write_arrays

    rng = np.random.default_rng(seed)
    cfg = SimConfig()
    scn = jax.tree.map(np.asarray, sample_scenarios(jax.random.key(seed), cfg, n))
    failed = np.arange(n) % 2 == 0
    t_fail = np.where(failed, rng.integers(length - 8, length - 1, n), -1)
    t_stop = np.where(failed, t_fail - rng.integers(3, 6, n), -1)
    lengths = np.where(failed, t_fail + 1, length)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    total = int(offsets[-1])
    frames = {"time": np.zeros(total, np.float32), "joint_pos": rng.normal(0, 1, (total, 6)).astype(np.float32),
              "joint_vel": rng.normal(0, 1, (total, 6)).astype(np.float32),
              "ee_pos": rng.normal(0, 0.3, (total, 3)).astype(np.float32),
              "object_pos": np.zeros((total, 3), np.float32), "object_quat": np.tile([1, 0, 0, 0], (total, 1)).astype(np.float32),
              "carrier_pos": np.zeros((total, 3), np.float32), "carrier_quat": np.tile([1, 0, 0, 0], (total, 1)).astype(np.float32),
              "object_com_z": np.zeros(total, np.float32), "carrier_com_z": np.zeros(total, np.float32)}
    risk = np.zeros(total, np.float32)
    motion = rng.normal(0, 0.05, (total, 6)).astype(np.float32)
    images = rng.integers(0, 40, (total, 2, image_size, image_size, 3)).astype(np.uint8)
    for i in range(n):
        lo, hi = offsets[i], offsets[i + 1]
        frames["time"][lo:hi] = np.arange(hi - lo) / 30.0
        if failed[i]:
            risk[lo:hi] = np.asarray(risk_curve(int(t_stop[i]), int(t_fail[i]), int(hi - lo), "hermite"))
            onset = max(int(t_stop[i]) - 4, 0)
            ramp = np.clip(np.arange(hi - lo) - onset, 0, None).astype(np.float32)
            motion[lo:hi, 0] += 0.2 * ramp
            motion[lo:hi, 3] -= 0.2 * ramp
            images[lo + onset:hi, 0, :4, :4] = 250
    frames["risk"] = risk
    frames["label"] = np.concatenate([(np.arange(lengths[i]) > t_stop[i]) & failed[i] for i in range(n)]).astype(np.int8)
    family = np.zeros(n, np.int32)
    traj = {"t_fail": t_fail.astype(np.int32), "t_stop": t_stop.astype(np.int32), "failed": failed,
            "monotone": np.ones(n, bool), "length": lengths.astype(np.int32),
            "split": stratified_split(failed, family, seed=seed).astype(np.int8), "family": family}
    manifest = {"config": {}, "sim": cfg.to_dict(), "families": list(cfg.object.families),
                "counts": {"trajectories": n, "failures": int(failed.sum())}, "synthetic": True}
    write_arrays(path, offsets, frames, traj, {k: v for k, v in vars(scn).items()}, manifest)
    feat = path / "features"
    feat.mkdir()
    np.save(feat / "motion.npy", motion)
    np.save(feat / "images.npy", images)
    (feat / "manifest.json").write_text(json.dumps({
        "schema_version": 1, "n_points": 64, "mode": "accumulate", "icp": {"iterations": 20, "trim": 1.0},
        "image_size": image_size, "arrays": {"motion": {"shape": list(motion.shape), "dtype": "float32"},
                                             "images": {"shape": list(images.shape), "dtype": "uint8"}}}))
    return path
