"""Configuration of the labeller and of dataset generation, with the two presets.

``LabelConfig`` is how t_stop is searched and how risks are drawn; ``DatasetConfig`` is what a dataset
run samples (count, box share, simulator overrides) and how it is written. Both validate on creation
and raise ``ConfigError`` naming the field, as the simulator's config does.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

from prefail_jax.configkit import ConfigError, check_bool, check_choice, check_scalar
from prefail_jax.sim.config import SimConfig
from prefail_jax.labeling.curves import CURVES
from prefail_jax.labeling.search import MAX_DEPTH, STRATEGIES

DEVICE_DEPTH = 2
"""Bisection levels a round of the device labeller when ``LabelConfig.depth`` is None (GPU and CPU MJX:
fewer ticks of the loop for the same labels; 3 levels gave no more, benchmarks/results)."""


@dataclasses.dataclass(frozen=True)
class LabelConfig:
    """How failures are labelled.

    The e-stop model and the settle horizon are the simulator's (``SimConfig.estop``): a replay runs
    ``latency_s + ramp_s + settle_s`` after the stop frame and fails if the object falls within it.
    """

    strategy: str = "bisection"
    """``bisection`` (the paper's), ``kary`` or ``sweep`` (every frame; checks monotonicity)."""
    k: int = 7
    """Candidate frames per rollout per round of the K-ary search, 1-64."""
    depth: int | None = None
    """Bisection: levels of the bisection tree run per round, 1-6 (``search.tree_candidates``): the same
    t_stop as plain bisection in ceil(rounds / depth) rounds, for 2^depth - 1 replays a failure a round.
    ``None`` (the default): ``DEVICE_DEPTH`` on the device labeller, where a frame's latency is the cost
    (H200, 16,384 scenarios: 328 labelled trajectories/s at 2 against 273 at 1 and 314 at 3), 1 for the
    host search, where the replays' work is (native on 2 cores: the search 1.3-1.5x as long at 2)."""
    curve: str = "hermite"
    """Risk interpolation: ``hermite``, ``bezier``, ``linear`` or ``step``."""
    max_replays_per_call: int = 16384
    """Replays per simulator call, bounding memory (a sweep asks for ~t_fail replays per failure)."""
    device: str = "auto"
    """Where the search runs on the ``mjx`` backend: ``auto``/``on``, the jitted device labeller
    (``labeling.device``: rollouts and every round in one compiled loop; bisection and kary), or
    ``off``, the host-driven search through ``Simulator.replay``. The native backend always searches
    from the host. ``on`` refuses the sweep."""
    lanes: int = 4096
    """Worlds the device labeller steps together (at most the scenarios per call)."""
    mixed: bool = False
    """Device labeller: every shape bucket in one loop, on one MJX model that holds every family's object
    geom (``sim.scene.MIXED``; a world switches off the other families' contact pairs), instead of one
    loop per bucket after the other. A tick then steps every scenario's lanes at once; its worlds
    collide six geoms where a bucket's collide one. MJX only (C MuJoCo does not honour the switch); off
    the device labeller it has no effect."""
    rest_speed: float = 0.002
    """Device labeller: a replay ends as safe once, after the arm has stopped, the object has moved slower
    than this (m/s) and turned slower than ``rest_spin`` for ``rest_frames`` frames in a row (its lane
    then takes the next job; the host search runs every replay to the end). 0 turns the rest exit off.
    ``benchmarks/rest_exit.py`` (full-length C MuJoCo replays at every stop frame from t_stop - 8 to
    t_fail - 1 of 1,626 failures, 32 k replays): no replay that this rule ends fell later, nor at 2.5x the
    thresholds; at 5x one of 6,500 did (README, "The rest exit")."""
    rest_spin: float = 0.02
    """Device labeller's rest exit: the object's angular speed under this (rad/s)."""
    rest_frames: int = 3
    """Device labeller's rest exit: frames in a row at rest."""
    rollout_exit: bool = True
    """Device labeller: a nominal rollout ends at its first fallen (or invalid) frame, where a dataset cuts
    a failure off and before which every replay starts, or once, after its reference motion has ended, the
    object has been at rest by the rest exit's thresholds (``rest_speed`` 0: never at rest); its later
    frames hold that frame's state. The labels are those of full rollouts (``benchmarks/rollout_exit.py``:
    no rollout that this rule ends at rest fell later); a failure that goes invalid only after its fall
    stays valid. False: every rollout runs all frames."""
    concurrent: bool = False
    """Device labeller, one loop per bucket: the buckets' loops are launched from one host thread each, at
    once, instead of one after another (the default). The labels are the same (each loop is the same program
    on the same data). A per-bucket tick is latency-bound (H100: 26 ms at 2,048 and at 4,096 lanes), and one
    loop's kernels fill some of another's waits for a few buckets: on one H100 1.19x the rate for two buckets,
    1.12x for three, 1.18x for two on a 2-core CPU; but for the default's six buckets at 16,384 scenarios
    0.86x and 0.98x (the rows in either order; ``bench_label_device.py --compare-concurrent``,
    ``benchmarks/results/gpu_h100_2026-12-22e.md``). Not with ``physics.mjx_impl="warp"`` on a GPU (XLA
    aborted executing Warp programs from several threads): ``Labeler`` refuses it. No effect with ``mixed``."""
    autotune: bool = True
    """Device labeller: XLA's GPU autotuning when its programs compile (False: ``xla_gpu_autotune_level`` 0
    for them alone). On one H100, six buckets at 16,384 from a cold cache: 95 s to compile in parallel
    threads without it against 100 s with it, 291 labelled/s against 311 (``gpu_session.sh`` step
    ``label_autotune``): not the compile's bottleneck. No effect off the GPU."""
    unroll: int = 1
    """Device labeller: physics substeps per iteration of the scan over a frame's substeps (XLA's
    ``unroll``, 1-200; ``physics.substeps``, 17, unrolls a frame): a longer loop body per launch for a
    longer compile (H100: 15% faster ticks at 6 or 17, compiles of 175-221 s instead of 20)."""

    def __post_init__(self):
        check_choice("label.strategy", self.strategy, STRATEGIES)
        check_choice("label.curve", self.curve, CURVES)
        check_scalar("label.k", self.k, 1, 64, integer=True)
        if self.depth is not None:
            check_scalar("label.depth", self.depth, 1, MAX_DEPTH, integer=True)
        check_scalar("label.max_replays_per_call", self.max_replays_per_call, 1, 1 << 20, integer=True)
        check_choice("label.device", self.device, ("auto", "on", "off"))
        if self.device == "on" and self.strategy == "sweep":
            raise ConfigError("label.device: the device labeller runs bisection and kary, not the sweep")
        check_scalar("label.lanes", self.lanes, 1, 1 << 20, integer=True)
        check_scalar("label.rest_speed", self.rest_speed, 0.0, 1.0)
        check_scalar("label.rest_spin", self.rest_spin, 0.0, 10.0)
        check_scalar("label.rest_frames", self.rest_frames, 1, 1000, integer=True)
        check_scalar("label.unroll", self.unroll, 1, 200, integer=True)
        for name in ("mixed", "rollout_exit", "concurrent", "autotune"):
            check_bool(f"label.{name}", getattr(self, name))

    def search_depth(self, on_device: bool) -> int:
        """Bisection levels a round of the search: ``depth``, or where it is None, ``DEVICE_DEPTH`` for the
        device labeller (``on_device``) and 1 for the host-driven search."""
        if self.depth is not None:
            return self.depth
        return DEVICE_DEPTH if on_device else 1


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """What a dataset run generates. ``sim`` holds overrides of ``SimConfig`` (``section.field`` keys)."""

    num_trajectories: int = 384
    """Scenarios sampled, simulated and labelled (each one trajectory)."""
    box_fraction: float = 0.25
    """Share of box scenarios; the rest are the diverse convex shapes."""
    seed: int = 0
    """Root of the scenarios' ``jax.random`` keys and of the split: the same seed, the same dataset."""
    shard_size: int = 512
    """Scenarios per shard: each shard is simulated, labelled and written on its own, so an
    interrupted run resumes at the first unfinished shard."""
    split: tuple[float, float, float] = (0.8, 0.1, 0.1)
    sim: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        check_scalar("dataset.num_trajectories", self.num_trajectories, 1, 10_000_000, integer=True)
        check_scalar("dataset.box_fraction", self.box_fraction, 0.0, 1.0)
        check_scalar("dataset.seed", self.seed, 0, 2**31 - 1, integer=True)
        check_scalar("dataset.shard_size", self.shard_size, 1, 1 << 20, integer=True)
        if (len(self.split) != 3 or any(not isinstance(s, (int, float)) or s < 0 for s in self.split)
                or abs(sum(self.split) - 1.0) > 1e-6 or self.split[0] <= 0):
            raise ConfigError(f"dataset.split: expected three non-negative shares summing to 1 with a "
                              f"positive train share, got {self.split!r}")
        self.sim_config()  # validates the overrides

    def sim_config(self) -> SimConfig:
        return SimConfig().with_overrides({**dict(self.sim), "object.box_fraction": self.box_fraction})

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["sim"] = dict(self.sim)
        d["split"] = list(self.split)
        return d


PRESETS: dict[str, DatasetConfig] = {
    # The paper's simulated set: about 540 box and 5,240 diverse-object trajectories (5,780 in all).
    "paper": DatasetConfig(num_trajectories=5780, box_fraction=540 / 5780, shard_size=2048),
    # The same scenarios simulated with a converged contact solver: Newton caps 20 / 20 instead of the speed-chosen
    # 4 / 6 (README, "Outcomes the float arithmetic decides"): 6.0% of the outcomes differ, half as many are
    # decided by sub-micron changes, and the twin foresees the falls better (experiment log row 95).
    "paper_converged": DatasetConfig(num_trajectories=5780, box_fraction=540 / 5780, shard_size=2048,
                                     sim={"physics.solver_iterations": 20, "physics.ls_iterations": 20}),
    # The default `python train.py` on a 2-core CPU: a few hundred trajectories, labelled in a minute.
    "small": DatasetConfig(num_trajectories=384, box_fraction=0.25, shard_size=192),
}


def preset(name: str, **overrides) -> DatasetConfig:
    """A named preset (``PRESETS``: ``paper``, ``paper_converged`` or ``small``) with field overrides; a ``sim``
    override adds to the preset's own (``section.field`` keys; the override's value where both name one)."""
    if name not in PRESETS:
        raise ConfigError(f"dataset preset: unknown {name!r}; choose from {sorted(PRESETS)}")
    base = PRESETS[name]
    if "sim" in overrides:
        overrides = {**overrides, "sim": {**dict(base.sim), **dict(overrides["sim"])}}
    return dataclasses.replace(base, **overrides)
