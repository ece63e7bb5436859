"""The ``native`` backend: C MuJoCo through ``mujoco.rollout``, multi-threaded, one model per world."""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from prefail_jax.sim import motion, world
from prefail_jax.sim.config import ServoConfig, SimConfig
from prefail_jax.sim.scenario import bucket_rows
from prefail_jax.sim.scene import MIXED, compile_scene
from prefail_jax.sim.types import Scenario, SimState


def default_threads() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


@functools.partial(jax.jit, static_argnames=("estop", "servo"))
def step_controls(scn: Scenario, times: jax.Array, stop_time: jax.Array, rate: jax.Array, estop,
                  servo: ServoConfig = ServoConfig()):
    """Set-points (B, steps, 6) at per-world step times ``times`` (B, steps), e-stop at ``stop_time`` (B,),
    speed override ``rate`` (B, steps), the servo gains of ``servo``. Open loops pass rate 1 through the
    same compiled graph as a closed loop, so both compute bit-identical set-points at rate 1."""
    return jax.vmap(lambda s, t, st, r: motion.controls(s, t, st, estop, r, servo))(scn, times, stop_time, rate)


class NativeRunner:
    """Runs batches of worlds of one shape bucket on C MuJoCo; keeps one thread pool alive."""

    def __init__(self, cfg: SimConfig, nthread: int | None = None, chunk_size: int | None = None):
        self.cfg = cfg
        self.nthread = nthread or default_threads()
        # Enough worlds per call to keep every thread busy; bounded so the per-step state output
        # (worlds x steps x state) stays a few hundred MB.
        self.chunk_size = chunk_size or max(64, 32 * self.nthread)
        self._pool = mj_rollout.Rollout(nthread=self.nthread)
        self._datas: dict[str, list[mujoco.MjData]] = {}

    def close(self):
        self._pool.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def run_bucket(self, family: str, scn: Scenario, state: SimState, start_frame: np.ndarray,
                   num_frames: int, stop_time: np.ndarray, progress=None) -> tuple[np.ndarray, np.ndarray]:
        """Simulates ``num_frames`` frames from ``state`` at per-world ``start_frame`` (B,); returns the
        state at every frame, ``qpos`` (B, T, nq) and ``qvel`` (B, T, nv), float64."""
        if family == MIXED:
            raise ValueError("run_bucket: the MIXED scene is MJX's (C MuJoCo's convex collider still reports "
                             "contacts of pairs switched off by their margin); run each bucket on its own scene")
        cfg, info = self.cfg, compile_scene(self.cfg, family)
        ph = cfg.physics
        b = scn.batch_size
        s = ph.substeps
        nstate = mujoco.mj_stateSize(info.model, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        if nstate != 1 + info.nq + info.nv:
            raise RuntimeError(f"unexpected state layout: {nstate} != 1 + nq + nv")
        if family not in self._datas:
            self._datas[family] = [mujoco.MjData(info.model) for _ in range(self.nthread)]
        datas = self._datas[family]
        qpos_out = np.empty((b, num_frames, info.nq))
        qvel_out = np.empty((b, num_frames, info.nv))
        scn = jax.tree.map(np.asarray, scn)
        updates = world.physics_updates(info, scn, cfg)
        # Step times from integer step counts (no accumulated rounding), per world.
        steps = (start_frame[:, None] * s + np.arange((num_frames - 1) * s)) * ph.timestep
        for lo in range(0, b, self.chunk_size):
            hi = min(b, lo + self.chunk_size)
            models = [world.world_model(info, scn, cfg, i, updates) for i in range(lo, hi)]
            # Pad every chunk to chunk_size so the control function compiles once per horizon.
            rows = np.minimum(np.arange(lo, lo + self.chunk_size), hi - 1)
            times = jnp.asarray(steps[rows].astype(np.float32))
            ctrl = np.asarray(step_controls(scn.take(rows), times, jnp.asarray(stop_time[rows].astype(np.float32)),
                                            jnp.ones_like(times), cfg.estop, cfg.servo), np.float64)[: hi - lo]
            init = np.concatenate([
                (start_frame[lo:hi, None] * s * ph.timestep).astype(np.float64),
                np.asarray(state.qpos[lo:hi], np.float64), np.asarray(state.qvel[lo:hi], np.float64)], 1)
            qpos_out[lo:hi, 0] = init[:, 1:1 + info.nq]
            qvel_out[lo:hi, 0] = init[:, 1 + info.nq:]
            if num_frames > 1:
                out, _ = self._pool.rollout(models, datas, init, ctrl)
                # out[:, k] is the state after step k: frame f > 0 is the state after step f * s - 1.
                ends = out[:, s - 1::s]
                qpos_out[lo:hi, 1:] = ends[..., 1:1 + info.nq]
                qvel_out[lo:hi, 1:] = ends[..., 1 + info.nq:]
            if progress is not None:
                progress(hi - lo)
        return qpos_out, qvel_out


class FrameStepper:
    """C MuJoCo worlds of scenarios ``scn`` advanced one frame at a time, the set-points chosen between
    frames (closed loops). Keeps one model per world; shares the runner's thread pool.

    The state is MuJoCo's full physics state, (B, 1 + nq + nv) float64: time, qpos, qvel. With warm
    start disabled it is all a step needs, so frame-by-frame stepping reproduces ``run_bucket``'s single
    call bit for bit under the same set-points.
    """

    def __init__(self, runner: NativeRunner, scn: Scenario):
        self.runner, self.cfg = runner, runner.cfg
        scn = jax.tree.map(np.asarray, scn)
        self.batch_size = scn.batch_size
        self._groups = []
        for family, idx in bucket_rows(self.cfg, scn):
            info = compile_scene(self.cfg, family)
            sub = scn.take(idx)
            updates = world.physics_updates(info, sub, self.cfg)
            models = [world.world_model(info, sub, self.cfg, i, updates) for i in range(idx.size)]
            if family not in runner._datas:
                runner._datas[family] = [mujoco.MjData(info.model) for _ in range(runner.nthread)]
            self._groups.append((idx, models, runner._datas[family]))

    def full_state(self, state: SimState, frame: int) -> np.ndarray:
        """(B, 1 + nq + nv) float64 of ``state`` at ``frame``."""
        b = self.batch_size
        t = np.full((b, 1), frame * self.cfg.physics.substeps * self.cfg.physics.timestep)
        return np.concatenate([t, np.asarray(state.qpos, np.float64), np.asarray(state.qvel, np.float64)], 1)

    def step(self, full: np.ndarray, ctrl: np.ndarray) -> np.ndarray:
        """Full states (B, 1 + nq + nv) one frame on under set-points ``ctrl`` (B, substeps, 6)."""
        s = self.cfg.physics.substeps
        if ctrl.shape != (self.batch_size, s, 6):
            raise ValueError(f"ctrl: expected ({self.batch_size}, {s}, 6), got {ctrl.shape}")
        out = np.empty_like(full)
        for idx, models, datas in self._groups:
            states, _ = self.runner._pool.rollout(models, datas, full[idx], np.asarray(ctrl[idx], np.float64))
            out[idx] = states[:, -1]
        return out
