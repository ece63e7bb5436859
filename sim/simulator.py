"""One interface over both backends: ``Simulator(cfg, backend).rollout(scenarios)``.

``rollout`` runs scenarios from their reset state over the whole horizon. ``replay`` continues saved
states from a given frame, optionally with an e-stop pressed at a given time per world: the labeller's
counterfactual replays. Both return a ``Rollout`` with identical layout on either backend.
"""

from __future__ import annotations

import functools
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from prefail_jax.distributed import concurrently
from prefail_jax.sim import world
from prefail_jax.sim.config import SimConfig
from prefail_jax.sim.motion import NEVER
from prefail_jax.sim.scenario import bucket_rows, validate_scenarios
from prefail_jax.sim.types import Rollout, Scenario, SimState
from prefail_jax.sim.world import padded_size

BACKENDS = ("mjx", "native")


def default_backend() -> str:
    """``mjx`` when JAX sees an accelerator, ``native`` (C MuJoCo) otherwise."""
    return "mjx" if jax.default_backend() in ("gpu", "cuda", "rocm", "tpu") else "native"


class Simulator:
    """Simulates scenario batches on ``backend`` (``"mjx"``, ``"native"`` or ``None`` for the default).

    Holds the backend's compiled functions or thread pool, so reuse one instance for many calls.
    ``stats`` accumulates simulated steps and seconds for throughput reports.
    """

    def __init__(self, cfg: SimConfig | None = None, backend: str | None = None, *,
                 nthread: int | None = None, unroll: int = 1):
        self.cfg = cfg or SimConfig()
        self.backend = backend or default_backend()
        if self.backend not in BACKENDS:
            raise ValueError(f"backend: unknown {self.backend!r}; choose from {BACKENDS}")
        if self.backend == "mjx":
            from prefail_jax.sim.mjx_backend import MjxRunner
            self._runner = MjxRunner(self.cfg, unroll=unroll)
        else:
            from prefail_jax.sim.native import NativeRunner
            self._runner = NativeRunner(self.cfg, nthread=nthread)
        self.stats = {"steps": 0, "seconds": 0.0}

    @property
    def num_frames(self) -> int:
        return self.cfg.physics.num_frames

    def rollout(self, scn: Scenario, progress: Callable[[int], None] | None = None) -> Rollout:
        """Simulates every scenario from its reset state for ``cfg.physics.horizon_s``."""
        validate_scenarios(scn, self.cfg)
        state = world.reset_states(self.cfg, scn)
        return self._run(scn, state, 0, self.num_frames, None, progress)

    def replay(self, scn: Scenario, state: SimState, start_frame, num_frames: int,
               stop_time=None, progress: Callable[[int], None] | None = None) -> Rollout:
        """Continues ``state`` (saved at ``start_frame``: an int, or (B,) ints, one per world) for
        ``num_frames`` frames.

        ``stop_time`` (B,) is when each world's e-stop is pressed (seconds; ``None`` or ``inf``: never);
        frame 0 of the result is ``state`` itself, and ``fail_frame`` counts from each world's t0.
        """
        validate_scenarios(scn, self.cfg)
        return self._run(scn, state, start_frame, num_frames, stop_time, progress)

    def frame_stepper(self, scn: Scenario):
        """A ``sim.native.FrameStepper`` over ``scn``: worlds advanced one frame at a time under set-points
        chosen between frames (closed loops). Native backend only for now: an MJX closed loop would
        carry the solver's warm start between frames inside one jitted scan."""
        if self.backend != "native":
            raise NotImplementedError("frame_stepper: closed loops run on the native backend "
                                      "(Simulator(cfg, 'native')); the MJX loop is not written yet")
        from prefail_jax.sim.native import FrameStepper

        validate_scenarios(scn, self.cfg)
        return FrameStepper(self._runner, scn)

    def _run(self, scn: Scenario, state: SimState, start_frame, num_frames: int, stop_time,
             progress) -> Rollout:
        b = scn.batch_size
        start = np.asarray(start_frame)
        if start.ndim == 0:
            start = np.full(b, start)
        if start.shape != (b,) or not np.issubdtype(start.dtype, np.integer) or np.any(start < 0):
            raise ValueError(f"start_frame: expected a non-negative int or ({b},) ints, got "
                             f"{np.asarray(start_frame).dtype} of shape {np.asarray(start_frame).shape}")
        start = start.astype(np.int64)
        if num_frames < 1:
            raise ValueError(f"num_frames must be at least 1, got {num_frames}")
        qpos0, qvel0 = np.asarray(state.qpos), np.asarray(state.qvel)
        info = world.compile_scene(self.cfg, self.cfg.object.families[0])
        if qpos0.shape != (b, info.nq) or qvel0.shape != (b, info.nv):
            raise ValueError(f"state: expected qpos {(b, info.nq)} and qvel {(b, info.nv)}, got "
                             f"{qpos0.shape} and {qvel0.shape}")
        stop = np.full(b, NEVER) if stop_time is None else np.asarray(stop_time, np.float64)
        if stop.shape != (b,):
            raise ValueError(f"stop_time: expected shape ({b},), got {stop.shape}")
        stop = np.where(np.isfinite(stop), np.minimum(stop, NEVER), NEVER)

        scn = jax.tree.map(np.asarray, scn)  # host copy: per-bucket selection stays off the device
        dtype = np.float64 if self.backend == "native" else np.float32
        qpos = np.empty((b, num_frames, info.nq), dtype)
        qvel = np.empty((b, num_frames, info.nv), dtype)
        t0 = time.perf_counter()
        jobs = bucket_rows(self.cfg, scn)

        def run(job):
            family, idx = job
            qp, qv = self._runner.run_bucket(family, scn.take(idx), SimState(qpos0[idx], qvel0[idx]), start[idx],
                                             num_frames, stop[idx], progress=progress)
            return np.asarray(qp), np.asarray(qv)

        # MJX: the buckets' compilations overlap in threads; native: each call already uses every thread.
        results = concurrently(run, jobs) if self.backend == "mjx" else [run(job) for job in jobs]
        for (_, idx), (qp, qv) in zip(jobs, results):
            qpos[idx], qvel[idx] = qp, qv
        self.stats["seconds"] += time.perf_counter() - t0
        self.stats["steps"] += b * (num_frames - 1) * self.cfg.physics.substeps
        return outputs(self.cfg, scn, qpos, qvel, start)


def outputs(cfg: SimConfig, scn: Scenario, qpos: np.ndarray, qvel: np.ndarray, start_frame=0,
            chunk: int = 2048) -> Rollout:
    """Per-frame outputs, computed in chunks of rollouts; the saved states keep their dtype.
    ``start_frame`` is an int or (B,) ints."""
    start = np.broadcast_to(np.asarray(start_frame, np.int32), qpos.shape[:1])
    parts = []
    for lo in range(0, qpos.shape[0], chunk):
        n = min(chunk, qpos.shape[0] - lo)
        # Pad (repeating the last world) so that labelling rounds of varying batch size reuse a
        # handful of compilations.
        rows = np.minimum(np.arange(lo, lo + padded_size(n)), lo + n - 1)
        # float32 on the host: JAX would otherwise compile a conversion per shape.
        out = _outputs_jit(cfg, scn.take(rows), jnp.asarray(qpos[rows].astype(np.float32)),
                           jnp.asarray(qvel[rows].astype(np.float32)), jnp.asarray(start[rows]))
        parts.append(jax.tree.map(lambda x: np.asarray(x)[:n], out))
    merged = jax.tree.map(lambda *xs: np.concatenate(xs), *parts)
    return merged.replace(qpos=qpos, qvel=qvel)


@functools.partial(jax.jit, static_argnames=("cfg",))
def _outputs_jit(cfg, scn, qpos, qvel, start_frame):
    return world.frame_outputs(cfg, scn, qpos, qvel, start_frame)


def simulate(scn: Scenario, cfg: SimConfig | None = None, backend: str | None = None) -> Rollout:
    """Convenience: ``Simulator(cfg, backend).rollout(scn)``."""
    return Simulator(cfg, backend).rollout(scn)
