"""Run by tests/test_distributed.py in its own process with two host CPU devices
(XLA_FLAGS=--xla_force_host_platform_device_count=2): sharded and one-device runs must agree."""

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from conftest import box_config, make_synthetic_dataset  # noqa: E402

from prefail_jax.distributed import data_mesh, shard  # noqa: E402
from prefail_jax.perception.features import chunk_motion, scenario_contours  # noqa: E402
from prefail_jax.model.config import RunConfig  # noqa: E402
from prefail_jax.evaluation import fit_validated  # noqa: E402
from prefail_jax.perception.relative_motion import relative_motion  # noqa: E402
from prefail_jax.sim import SimConfig, Simulator, sample_scenarios  # noqa: E402


def main(tmp: Path) -> dict:
    assert jax.device_count() == 2, jax.devices()
    out = {"devices": jax.device_count()}
    # 1. Training: data-parallel over 2 devices vs one device, same global batch.
    data = make_synthetic_dataset(tmp / "data", n=24)
    cfg = RunConfig().with_overrides(["model.cnn_width=8", "model.image_features=16", "train.batch_size=16",
                                      "train.steps_per_chunk=4", "train.epochs=1", "train.warmup_steps=2"])
    losses = {}
    for name, devices in (("two", None), ("one", jax.devices()[:1])):
        fit_validated(data, tmp / name, cfg, progress=False, stop_after_steps=12, devices=devices)
        losses[name] = [json.loads(line)["loss"] for line in open(tmp / name / "metrics.jsonl")
                        if '"train"' in line]
    out["loss_two"], out["loss_one"] = losses["two"], losses["one"]
    # 2. Feature extraction: the sharded chunk function vs the plain computation on one device.
    sim_cfg = SimConfig().with_overrides({"physics.horizon_s": 0.5})
    scn = sample_scenarios(jax.random.key(3), sim_cfg, 4)
    roll = Simulator(sim_cfg, "native").rollout(scn)
    poses = tuple(np.asarray(getattr(roll, k)) for k in ("object_pos", "object_quat", "carrier_pos", "carrier_quat"))
    sharded = chunk_motion(sim_cfg, shard(jax.tree.map(np.asarray, scn)), *shard(poses), 64, 64, "accumulate", 20,
                           1.0)[0]
    out["motion_sharding"] = str(sharded.sharding)
    obj, car = scenario_contours(sim_cfg, scn, *[jnp.asarray(p) for p in poses], 64, 64)
    plain = relative_motion(obj, car)
    out["motion_max_diff"] = float(jnp.max(jnp.abs(jnp.asarray(sharded) - plain)))
    # 3. MJX rollouts split over the devices vs the same worlds on one device.
    mjx_cfg = box_config(**{"physics.horizon_s": 0.2, "estop.settle_s": 0.0})  # chunks of 10 frames
    mscn = sample_scenarios(jax.random.key(5), mjx_cfg, 2)
    sim = Simulator(mjx_cfg, "mjx")
    two = sim.rollout(mscn)
    from prefail_jax.sim import mjx_backend, world
    model = mjx_backend.put_model(mjx_cfg, "box")
    chunk = mjx_backend.MjxRunner(mjx_cfg).chunk
    options = mjx_backend.compiler_options(mjx_cfg.physics.graph_schedule)  # as the runner compiles it
    advance = jax.jit(lambda *a: mjx_backend.advance(mjx_cfg, "box", model, 1, chunk, *a), compiler_options=options)
    state = world.reset_state(mjx_cfg, mscn)
    data = mjx_backend.start_data(mjx_cfg, "box", jnp.asarray(state.qpos, jnp.float32), jnp.asarray(state.qvel, jnp.float32))
    data, qpos_one, _ = advance(mscn, data, jnp.zeros(2, jnp.int32), jnp.full((2,), 1e6))
    qpos_one = jnp.concatenate([jnp.asarray(state.qpos, jnp.float32)[:, None], qpos_one], 1)[:, :two.qpos.shape[1]]
    out["mjx_max_diff"] = float(jnp.max(jnp.abs(jnp.asarray(two.qpos) - qpos_one)))
    out["mesh"] = str(data_mesh())
    return out


if __name__ == "__main__":
    print(json.dumps(main(Path(sys.argv[1]))))
