"""Randomized UR5 lift-and-place rollouts on MJX (accelerator) and C MuJoCo (CPU), one interface.

Typical use::

    import jax
    from prefail_jax import sim

    cfg = sim.SimConfig()
    scenarios = sim.sample_scenarios(jax.random.key(0), cfg, 64)
    rollout = sim.Simulator(cfg).rollout(scenarios)   # mjx with an accelerator, native otherwise
    print(rollout.failed.mean())
"""

from prefail_jax.sim.config import (ConfigError, EStopConfig, ObjectConfig, PanelConfig, PhysicsConfig,
                                    SceneVisualConfig, ServoConfig, SimConfig, TrajectoryConfig)
from prefail_jax.sim.motion import NEVER, controls, nominal_reference, reference
from prefail_jax.sim.scenario import sample_scenarios, validate_scenarios
from prefail_jax.sim.scene import SceneInfo, compile_scene, scene_xml
from prefail_jax.sim.simulator import BACKENDS, Simulator, default_backend, simulate
from prefail_jax.sim.storage import load_batch, save_batch, summarize
from prefail_jax.sim.types import Rollout, Scenario, SimState

__all__ = [
    "BACKENDS", "ConfigError", "EStopConfig", "NEVER", "ObjectConfig", "PanelConfig", "PhysicsConfig",
    "Rollout", "Scenario", "SceneInfo", "SceneVisualConfig", "ServoConfig", "SimConfig", "SimState", "Simulator",
    "TrajectoryConfig", "compile_scene", "controls", "default_backend", "load_batch",
    "nominal_reference", "reference", "sample_scenarios", "save_batch", "scene_xml", "simulate",
    "summarize", "validate_scenarios",
]
