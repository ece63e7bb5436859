"""The ``mjx`` backend: MuJoCo XLA, jit + vmap over worlds + ``lax.scan`` over frames and substeps.

Per-world physics lives in batched model fields (``world.physics_updates``); ``vmap`` maps over them with
the rest of the model shared. One compiled function per shape bucket and batch size advances a chunk
of frames from a carried MJX state, as many as an e-stop replay needs after its stop frame (40 by
default: latency + ramp + settle); any frame count runs as a host loop over chunks, so
150-frame rollouts and 41-frame replays share it. Batches are padded to a few fixed sizes so that
repeated calls (labelling rounds) reuse compilations. Every program that steps MJX is compiled with
``compiler_options()`` (on a CPU, XLA's legacy loop emitter: 30-60x faster steps; on a GPU, the CUDA graphs'
scheduling of ``physics.graph_schedule``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
import warnings

import jax
import jax.numpy as jnp
import numpy as np

with contextlib.redirect_stdout(io.StringIO()):  # MJX prints a notice when the optional Warp is absent
    from mujoco import mjx

from prefail_jax.distributed import per_device, round_up, shard
from prefail_jax.sim import motion, world
from prefail_jax.sim.world import padded_size
from prefail_jax.sim.config import GRAPH_SCHEDULES, PhysicsConfig, SimConfig
from prefail_jax.sim.scene import compile_scene
from prefail_jax.sim.types import Scenario, SimState


CPU_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
"""XLA options of MJX programs on a CPU. XLA:CPU's fusion emitters recompute a fused producer for every
element that reads it, so a chain of quaternion products down the arm's bodies (``mjx.kinematics``)
costs exponentially in its depth: 5 ms a world on the 2-core CPU, 93-99% of a step. The legacy loop
emitter computes each once: kinematics 700x faster, a whole ``mjx.step`` 39x, the project's frame 67x
(16 box worlds; ``benchmarks/profile_step.py``, ``benchmarks/results/mjx_cpu_emitters_cpu.md``)."""


GRAPH_OPTION = "xla_gpu_command_buffer_scheduling_mode"
"""XLA's option for how the kernels of a CUDA graph (command buffer) are scheduled on a GPU."""


def graph_options(graph_schedule: str) -> dict:
    """XLA options of MJX programs on a GPU for ``physics.graph_schedule``: none for ``lhs`` (XLA's
    default, a graph's kernels one after another), ``CONCURRENT`` scheduling for ``concurrent``."""
    if graph_schedule not in GRAPH_SCHEDULES:
        raise ValueError(f"graph_schedule must be one of {GRAPH_SCHEDULES}, got {graph_schedule!r}")
    return {} if graph_schedule == "lhs" else {GRAPH_OPTION: graph_schedule.upper()}


def _accepted(options: dict) -> bool:
    """Whether this process's XLA compiles a program with ``options``."""
    try:
        jax.jit(lambda x: x + 1, compiler_options=options).lower(1.0).compile()
    except jax.errors.JaxRuntimeError:
        return False
    return True


@functools.cache
def compiler_options(graph_schedule: str = PhysicsConfig.graph_schedule) -> dict:
    """XLA options for ``jax.jit(..., compiler_options=...)`` of every program that steps MJX: on a CPU
    ``CPU_OPTIONS`` (where its XLA knows them), on a GPU ``graph_options(graph_schedule)``
    (``physics.graph_schedule``); ``{}`` where XLA has retired an option (with a warning on a GPU)."""
    if jax.default_backend() == "cpu":
        return dict(CPU_OPTIONS) if _accepted(CPU_OPTIONS) else {}  # else an XLA without the legacy emitter
    options = graph_options(graph_schedule)
    if options and not _accepted(options):
        warnings.warn(f"this XLA does not take {options}: physics.graph_schedule={graph_schedule!r} has no effect")
        return {}
    return options


class MjxRunner:
    """Runs batches of worlds of one shape bucket on MJX, the batch split over all devices."""

    def __init__(self, cfg: SimConfig, unroll: int = 1):
        self.cfg = cfg
        self.unroll = unroll
        self._fns = {}
        self._sizes: dict[str, set[int]] = {}  # batch sizes compiled per bucket
        # One replay is one chunk; a rollout a few (frames past its end are simulated and dropped).
        self.chunk = cfg.replay_frames - 1

    def _fn(self, family: str):
        if family not in self._fns:
            # Worlds are independent: each device simulates its own slice of the batch.
            model = put_model(self.cfg, family)
            self._fns[family] = (
                jax.jit(per_device(lambda q, v: start_data(self.cfg, family, q, v))),
                jax.jit(per_device(functools.partial(advance, self.cfg, family, model, self.unroll, self.chunk)),
                        compiler_options=compiler_options(self.cfg.physics.graph_schedule)))
        return self._fns[family]

    def run_bucket(self, family: str, scn: Scenario, state: SimState, start_frame: np.ndarray,
                   num_frames: int, stop_time: np.ndarray, progress=None):
        b = scn.batch_size
        n = padded_size(b)
        # Reuse a compiled batch size up to 4x larger: labelling rounds shrink, and one MJX
        # compilation of the scene costs more than simulating the padding.
        sizes = self._sizes.setdefault(family, set())
        n = round_up(min([s for s in sizes if n <= s <= 4 * n], default=n))
        sizes.add(n)
        pad = lambda x: jnp.concatenate([x, jnp.repeat(x[:1], n - b, axis=0)]) if n > b else x
        scn_p, qpos0, qvel0, stop, start = shard((
            jax.tree.map(lambda x: pad(jnp.asarray(x)), scn), pad(jnp.asarray(state.qpos, jnp.float32)),
            pad(jnp.asarray(state.qvel, jnp.float32)), pad(jnp.asarray(stop_time, jnp.float32)),
            pad(jnp.asarray(start_frame, jnp.int32))))
        start_fn, advance = self._fn(family)
        data = start_fn(qpos0, qvel0)
        qpos, qvel = [qpos0[:, None]], [qvel0[:, None]]
        for done in range(0, num_frames - 1, self.chunk):
            data, qp, qv = advance(scn_p, data, start + done, stop)
            qpos.append(qp)
            qvel.append(qv)
        qpos = jnp.concatenate(qpos, axis=1)[:, :num_frames]
        qvel = jnp.concatenate(qvel, axis=1)[:, :num_frames]
        if progress is not None:
            jax.block_until_ready(qpos)
            progress(b)
        return qpos[:b], qvel[:b]


@functools.lru_cache(maxsize=None)
def put_model(cfg: SimConfig, family: str) -> mjx.Model:
    """The MJX model of one shape bucket (on the default device, ``physics.mjx_impl``'s implementation),
    built once per config and bucket."""
    impl, graph = cfg.physics.mjx_impl, cfg.physics.warp_graph
    if impl == "jax":
        return mjx.put_model(compile_scene(cfg, family).model, impl=impl)
    if not mjx_warp_installed():
        raise RuntimeError('physics.mjx_impl "warp" needs warp-lang: pip install -e ".[warp]"')
    import warp

    warp.config.quiet = True  # no line per kernel module it loads (hundreds a model)
    mode = {} if graph == "auto" else {"graph_mode": getattr(warp.JaxCallableGraphMode, graph.upper())}
    return quiet_iterations(mjx.put_model(compile_scene(cfg, family).model, impl=impl, **mode))


def mjx_warp_installed() -> bool:
    """warp-lang is importable, so MJX can run its Warp implementation."""
    try:
        import warp  # noqa: F401
    except ImportError:
        return False
    return True


def quiet_iterations(model: mjx.Model) -> mjx.Model:
    """A Warp model that does not print a line whenever the Newton solver or its line search stops at
    its iteration cap: the scene's caps (``physics.solver_iterations``, ``ls_iterations``) are chosen, as
    MJX's JAX code and C MuJoCo apply them silently. Every other overflow warning (contact and
    constraint buffers) stays on. Models of MuJoCo Warp versions without these flags are returned as
    they are."""
    from mujoco.mjx.third_party import mujoco_warp as mjw

    opt = model.opt._impl  # MJX keeps the Warp-only options there
    kinds = getattr(mjw, "OverflowType", None)
    if kinds is None or not hasattr(opt, "warn_overflow"):
        return model
    mask = int(kinds.ITERATIONS) | int(kinds.LS_ITERATIONS)
    return model.replace(opt=model.opt.replace(_impl=opt.replace(warn_overflow=int(opt.warn_overflow) & ~mask)))


def blank_data(cfg: SimConfig, family: str, worlds: int):
    """MJX data of one world of bucket ``family`` at the model's defaults, in ``physics.mjx_impl``'s
    layout, for calls that step ``worlds`` worlds at once: MuJoCo Warp's contact buffer is shared by
    every world of a call, so it holds as many contacts as one world's default buffer times ``worlds``
    (a world whose contacts do not fit gets none, and its object falls through the panel). Called inside
    the traced function that uses it (not cached: inside a trace its arrays are the trace's)."""
    m = compile_scene(cfg, family).model
    if cfg.physics.mjx_impl == "jax":
        return mjx.make_data(m, impl="jax")
    one = mjx.make_data(m, impl="warp")  # its contact buffer (every ``contact__*`` field) is sized for one world
    per_world = next(getattr(one._impl, f.name).shape[0] for f in dataclasses.fields(one._impl)
                     if f.name.startswith("contact__"))
    return mjx.make_data(m, impl="warp", naconmax=per_world * worlds)


def start_data(cfg: SimConfig, family: str, qpos0, qvel0):
    """Fresh MJX data of B worlds of bucket ``family`` at the given states (B, nq) / (B, nv), in one
    call's layout (``blank_data`` for B worlds) (jittable)."""
    blank = blank_data(cfg, family, qpos0.shape[0])
    return jax.vmap(lambda q, v: blank.replace(qpos=q, qvel=v))(qpos0, qvel0)


def advance(cfg: SimConfig, family: str, model: mjx.Model, unroll: int, chunk: int, scn: Scenario,
            data, start_frame, stop_time):
    """Advances B worlds, each at its own frame ``start_frame`` (B,), by ``chunk`` frames: the final
    data and the states (B, chunk, nq / nv) at the frames after the start."""
    step_frame = frame_stepper(cfg, family, model, scn, unroll)

    def frame(d, k):
        d = step_frame(d, start_frame + k, stop_time)
        return d, (d.qpos, d.qvel)

    data, (qpos, qvel) = jax.lax.scan(frame, data, jnp.arange(chunk))
    return data, jnp.swapaxes(qpos, 0, 1), jnp.swapaxes(qvel, 0, 1)


def batched_model(cfg: SimConfig, family: str, model: mjx.Model, scn: Scenario):
    """The MJX model of bucket ``family`` with the per-world fields of scenarios ``scn`` (B,), and the
    ``vmap`` axes that map over those fields and share the rest (jittable)."""
    fields = world.batched_fields(compile_scene(cfg, family), scn, cfg)
    in_axes = jax.tree.map(lambda _: None, model).tree_replace({k: 0 for k in fields})
    return model.tree_replace(fields), in_axes


def substepper(cfg: SimConfig, family: str, model: mjx.Model, scn: Scenario):
    """``substep(data, u)``: B worlds of scenarios ``scn`` (B,) one physics step on under set-points ``u``
    (B, 6) (jittable). The per-world physics of ``scn`` is batched into the model once here."""
    batched, in_axes = batched_model(cfg, family, model, scn)
    step = jax.vmap(mjx.step, in_axes=(in_axes, 0))
    return lambda data, u: step(batched, data.replace(ctrl=u))


def physics_stepper(cfg: SimConfig, family: str, model: mjx.Model, scn: Scenario, unroll: int = 1):
    """``advance(data, ctrl)``: B worlds of scenarios ``scn`` (B,) through the substeps of one frame
    under set-points ``ctrl`` (B, substeps, 6) (jittable; ``substepper`` for each)."""
    substep = substepper(cfg, family, model, scn)

    def advance(data, ctrl):
        data, _ = jax.lax.scan(lambda d, u: (substep(d, u), None), data, jnp.swapaxes(ctrl, 0, 1), unroll=unroll)
        return data

    return advance


def frame_controls(cfg: SimConfig, scn: Scenario):
    """``controls(frame, stop_time)``: the set-points (B, substeps, 6) of the substeps of each world's
    ``frame`` (B,) int, e-stop at ``stop_time`` (B,) s, for scenarios ``scn`` (B,) (jittable)."""
    ph = cfg.physics
    sub = jnp.arange(ph.substeps)
    ctrl_fn = jax.vmap(lambda s, t, st: motion.controls(s, t, st, cfg.estop, servo=cfg.servo))

    def controls(frame, stop_time):
        times = (frame[:, None] * ph.substeps + sub) * ph.timestep  # (B, substeps)
        return ctrl_fn(scn, times, stop_time)

    return controls


def frame_stepper(cfg: SimConfig, family: str, model: mjx.Model, scn: Scenario, unroll: int = 1):
    """``step_frame(data, frame, stop_time)``: B worlds of scenarios ``scn`` (B,), each at its own
    ``frame`` (B,) int, one frame on (the substeps of its controls, e-stop at ``stop_time`` (B,) s).
    Shared by the runner's chunks and the device labeller's lanes (jittable)."""
    advance = physics_stepper(cfg, family, model, scn, unroll)
    controls = frame_controls(cfg, scn)
    return lambda data, frame, stop_time: advance(data, controls(frame, stop_time))
