"""Labelling simulated rollouts: t_fail, t_stop by batched counterfactual replays, risk curves.

``Labeler(sim, label_cfg).label(scenarios, rollout)`` labels rollouts a user already has;
``label_scenarios`` simulates them first. Both backends run the replays through the same
``Simulator.replay``: each search round is one batched call over every unfinished failure.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from prefail_jax.configkit import ConfigError
from prefail_jax.distributed import concurrently
from prefail_jax.labeling.config import LabelConfig
from prefail_jax.labeling.curves import class_labels, risk_curves
from prefail_jax.labeling.search import SearchResult, search_stop_frames
from prefail_jax.sim.scenario import bucket_rows, validate_scenarios
from prefail_jax.sim.scene import MIXED, compile_scene
from prefail_jax.sim.simulator import Simulator, outputs
from prefail_jax.sim.world import padded_size
from prefail_jax.sim.types import Rollout, Scenario, SimState


@struct.dataclass
class Labels:
    """Labels of B rollouts of T frames."""

    t_fail: np.ndarray
    """(B,) int32 first frame with the object down; -1 for successes and invalid rollouts."""
    t_stop: np.ndarray
    """(B,) int32 latest frame whose e-stop prevents the fall; -1 for successes, invalid rollouts and
    failures with no safe frame (tell them apart with ``failed``)."""
    failed: np.ndarray  # (B,) bool, valid rollouts only
    valid: np.ndarray  # (B,) bool, the simulator's validity flag
    monotone: np.ndarray
    """(B,) bool: False where a sweep found the outcome not monotone in the stop frame."""
    risk: np.ndarray  # (B, T) float32 in [0, 1], 1 from t_fail on
    label: np.ndarray  # (B, T) int8, 1 strictly after t_stop
    length: np.ndarray
    """(B,) int32 frames kept by the hard cut-off: t_fail + 1 for failures, T for successes, 0 for
    invalid rollouts (which never enter a dataset)."""


def bucket_lanes(families, counts: np.ndarray, cap: int) -> dict[str, int]:
    """Lanes per bucket of the device labeller: as many as the bucket's scenarios in the first batch
    and a tenth more (later batches of the run may hold a few more), in multiples of 64, at most
    ``cap``; not the largest bucket's power of two for all (the paper preset: its 540 boxes on 640
    lanes, not 2,048). Every tick steps all lanes, busy or not."""
    return {f: min(cap, -(-int(1.1 * c + 0.5) // 64) * 64) for f, c in zip(families, counts) if c}


def check_launch(cfg: LabelConfig, mjx_impl: str, platform: str) -> None:
    """``ConfigError`` for a launch that is known to fail: ``label.concurrent`` with MuJoCo Warp
    (``physics.mjx_impl="warp"``) on a GPU, where XLA aborted the process when several host threads ran
    the buckets' Warp programs at once (one H100, 2026-12-22; on the CPU it runs)."""
    if cfg.concurrent and mjx_impl == "warp" and platform == "gpu":
        raise ConfigError("label.concurrent: not with physics.mjx_impl='warp' on a GPU (XLA aborts running "
                          "Warp programs from several threads); set label.concurrent=false")


class Labeler:
    """Finds t_stop for the failures of a batch by replays on ``sim`` (either backend)."""

    def __init__(self, sim: Simulator, cfg: LabelConfig | None = None):
        self.sim = sim
        self.cfg = cfg or LabelConfig()
        check_launch(self.cfg, sim.cfg.physics.mjx_impl, jax.default_backend())
        self.stats = {"rounds": 0, "replays": 0, "replay_steps": 0, "invalid_replays": 0, "rest_exits": 0,
                      "rollout_frames": 0, "rollout_rest_exits": 0}
        self._device = None  # the DeviceLabeler, built on the first batch (its size fixes the shapes)

    def sharing_programs(self, cfg: LabelConfig) -> "Labeler":
        """A labeller of ``cfg`` on the same simulator, with stats of its own, that runs this one's compiled
        device programs (a benchmark times both ways of launching them without compiling twice). ``cfg``
        may differ from this labeller's config in ``concurrent`` only; ``ValueError`` otherwise."""
        if dataclasses.replace(cfg, concurrent=self.cfg.concurrent) != self.cfg:
            raise ValueError("cfg: a labeller sharing compiled programs may differ in label.concurrent only")
        other = Labeler(self.sim, cfg)
        other._device = self._device
        return other

    @property
    def device_labeler(self):
        """The ``DeviceLabeler`` in use (its ``compile_s``, ``worlds``, ``lanes``), None before the
        first device batch or off the device."""
        return self._device

    @property
    def on_device(self) -> bool:
        """``label_scenarios`` runs the jitted device labeller (mjx backend, ``label.device``)."""
        return (self.sim.backend == "mjx" and self.cfg.device != "off"
                and self.cfg.strategy in ("bisection", "kary"))

    @property
    def replay_frames(self) -> int:
        """Frames of one replay: the stop frame itself, then latency + ramp + settle."""
        return self.sim.cfg.replay_frames

    def oracle(self, scn: Scenario, rollout: Rollout) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        """(rollout index, stop frame) pairs -> True where the object still falls after that e-stop.

        A replay that goes invalid (NaN, runaway speed) counts as a fall: the stop is not shown safe."""
        fps = self.sim.cfg.physics.frame_rate_hz
        limit = self.cfg.max_replays_per_call

        def fails(rows: np.ndarray, frames: np.ndarray) -> np.ndarray:
            out = np.empty(rows.size, bool)
            for lo in range(0, rows.size, limit):
                r, f = rows[lo:lo + limit], frames[lo:lo + limit]
                rep = self.sim.replay(scn.take(r), _state_at(rollout, r, f), f, self.replay_frames,
                                      stop_time=f / fps)
                valid = np.asarray(rep.valid)
                out[lo:lo + limit] = (np.asarray(rep.fail_frame) >= 0) | ~valid
                self.stats["invalid_replays"] += int((~valid).sum())
                self.stats["replay_steps"] += r.size * (self.replay_frames - 1) * self.sim.cfg.physics.substeps
            return out

        return fails

    def label(self, scn: Scenario, rollout: Rollout, progress: Callable[[int], None] | None = None
              ) -> Labels:
        """Labels ``rollout`` (simulated from ``scn`` with this simulator's config) by host-driven
        replays."""
        b, t = np.asarray(rollout.fail_frame).shape[0], np.asarray(rollout.time).shape[1]
        if scn.batch_size != b:
            raise ValueError(f"scenarios: batch of {scn.batch_size} does not match the rollout's {b}")
        if np.asarray(rollout.time)[:, 0].max(initial=0) > 0:
            raise ValueError("rollout: labelling needs rollouts that start at frame 0 (t0)")
        scn = jax.tree.map(np.asarray, scn)  # host arrays: per-round selection stays off the device
        t_fail = np.asarray(rollout.fail_frame).astype(np.int32)  # already -1 where invalid
        idx = np.flatnonzero(t_fail >= 0)
        t_stop = np.full(b, -1, np.int32)
        monotone = np.ones(b, bool)
        if idx.size:
            fails = self.oracle(scn, rollout)
            res: SearchResult = search_stop_frames(
                lambda rows, frames: fails(idx[rows], frames), t_fail[idx], self.cfg.strategy,
                self.cfg.k, progress, depth=self.cfg.search_depth(on_device=False))
            t_stop[idx], monotone[idx] = res.t_stop, res.monotone
            self.stats["rounds"] += res.rounds
            self.stats["replays"] += res.replays
        return self._labels(t_fail, t_stop, np.asarray(rollout.valid, bool), monotone, t)

    def _labels(self, t_fail, t_stop, valid, monotone, t: int) -> Labels:
        failed = t_fail >= 0
        risk = np.asarray(risk_curves(jnp.asarray(t_stop), jnp.asarray(t_fail), t, self.cfg.curve))
        label = np.asarray(class_labels(t_stop, t_fail, t))
        length = np.where(failed, t_fail + 1, np.where(valid, t, 0)).astype(np.int32)
        return Labels(t_fail=t_fail, t_stop=t_stop, failed=failed, valid=valid, monotone=monotone,
                      risk=risk, label=label, length=length)

    def prepare(self, scn: Scenario) -> dict[str, float]:
        """Builds the device labeller for batches like ``scn`` and compiles the labellers of the buckets
        ``scn`` holds, without labelling (a benchmark times the compilation apart this way). The first
        batch fixes the shapes: buckets are labelled one after the other, in calls of as many worlds as
        the batch's largest bucket holds (padded), or (``label.mixed``) all at once in calls of the
        batch's size. Returns the compile seconds per bucket (``sim.scene.MIXED`` for the one of a mixed
        run); ``{}`` where not ``on_device``."""
        if not self.on_device:
            return {}
        from prefail_jax.labeling.device import DeviceLabeler  # imports MJX

        jobs = self._device_jobs(scn)
        if self._device is None:  # calls sized for the largest job
            families = [family for family, _ in jobs]
            counts = np.array([idx.size for _, idx in jobs])
            worlds = padded_size(int(counts.max()))
            # A tick's cost grows with its lanes (H100: twice the lanes of the worlds gave 133 labelled/s
            # against 242 at as many), so no more lanes than worlds.
            lanes = min(worlds, self.cfg.lanes)
            self._device = DeviceLabeler(self.sim.cfg, self.cfg, worlds=worlds, lanes=lanes, bucket_lanes=(
                None if self.cfg.mixed else bucket_lanes(families, counts, lanes)))
        return self._device.compile([family for family, _ in jobs], scn)

    def _device_jobs(self, scn: Scenario) -> list[tuple[str, np.ndarray]]:
        """(family, rows) of the device labeller's calls: one per bucket, or one ``MIXED`` for all."""
        if self.cfg.mixed:
            return [(MIXED, np.arange(scn.batch_size))]
        return bucket_rows(self.sim.cfg, scn)

    def label_scenarios(self, scn: Scenario, progress: Callable[[int], None] | None = None
                        ) -> tuple[Rollout, Labels]:
        """Simulates ``scn`` from reset, then labels the rollouts: on the device in one jitted loop per
        shape bucket (``label.mixed``: one for all; ``label.concurrent``: the buckets' loops launched at once)
        where ``on_device``, else a rollout and host-driven replays."""
        if not self.on_device:
            rollout = self.sim.rollout(scn)
            return rollout, self.label(scn, rollout, progress)
        validate_scenarios(scn, self.sim.cfg)
        scn = jax.tree.map(np.asarray, scn)
        self.prepare(scn)
        b, t = scn.batch_size, self.sim.num_frames
        info = compile_scene(self.sim.cfg, self.sim.cfg.object.families[0])
        qpos, qvel = np.empty((b, t, info.nq), np.float32), np.empty((b, t, info.nv), np.float32)
        t_fail, t_stop, valid = np.full(b, -1, np.int32), np.full(b, -1, np.int32), np.zeros(b, bool)
        ticks = used = rounds = steps = 0
        jobs = self._device_jobs(scn)
        run = lambda job: self._device.label_bucket(job[0], scn.take(job[1]))
        outs = concurrently(run, jobs) if self.cfg.concurrent else map(run, jobs)
        for (family, idx), out in zip(jobs, outs):
            qpos[idx], qvel[idx], t_fail[idx], t_stop[idx], valid[idx] = (
                out.qpos, out.qvel, out.t_fail, out.t_stop, out.valid)
            for key in ("rounds", "replays", "rest_exits", "rollout_frames", "rollout_rest_exits"):
                self.stats[key] += out.stats[key]
            rounds = max(rounds, out.stats["rounds"])
            ticks += out.stats["ticks"]
            used += out.stats["lane_use"] * out.stats["ticks"]
            self.stats["replay_steps"] += out.stats["replay_frames"] * self.sim.cfg.physics.substeps
            steps += out.stats["rollout_frames"] * self.sim.cfg.physics.substeps
            if progress is not None:
                progress(idx.size)
        # This call's figures: the most rounds any scenario needed, the loop's iterations over its buckets
        # (each one frame of every lane: the wall time where a frame's latency is the cost), the share of
        # lane-frames that ran.
        self.stats.update(last_rounds=rounds, last_ticks=ticks, lane_use=used / max(ticks, 1))
        rollout = outputs(self.sim.cfg, scn, qpos, qvel)
        # The rollout's own tests of the same saved states; a disagreement would be a rounding
        # difference between two compiled programs, counted so that it shows.
        self.stats["fail_frame_mismatch"] = self.stats.get("fail_frame_mismatch", 0) + int(
            np.sum(np.asarray(rollout.fail_frame) != t_fail))
        self.sim.stats["steps"] += steps
        return rollout, self._labels(t_fail, t_stop, valid, np.ones(b, bool), t)


def _state_at(rollout: Rollout, rows: np.ndarray, frames: np.ndarray) -> SimState:
    return SimState(np.asarray(rollout.qpos)[rows, frames], np.asarray(rollout.qvel)[rows, frames])


def label_batch(scn: Scenario, sim_cfg=None, label_cfg: LabelConfig | None = None,
                backend: str | None = None) -> tuple[Rollout, Labels]:
    """Simulates and labels a batch of scenarios in one call (a new ``Simulator`` each time: keep a
    ``Labeler`` for repeated batches so compiled functions and thread pools are reused)."""
    return Labeler(Simulator(sim_cfg, backend), label_cfg).label_scenarios(scn)
