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
    """A tiny labelled dataset with features whose failures announce themselves (see
    ``prefail_jax.synthetic``), in the real formats, so loading, training and evaluation run on it."""
    from prefail_jax.synthetic import write_synthetic_dataset

    return write_synthetic_dataset(path, n=n, length=length, image_size=image_size, seed=seed)
