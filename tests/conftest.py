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
