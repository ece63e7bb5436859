"""One time line per episode: the two cameras paired frame by frame, the arm resampled onto it.

Cameras need not be synchronised: each top-camera frame is paired with the side camera's nearest
frame, the later of the two stamps is the step's time, and pairs further apart than ``max_gap_s``
(default: half the top camera's median frame period) are dropped and counted. The arm's state (UR
RTDE: 125-500 Hz) is linearly interpolated at the step times; so is the program's reference (the
plan) at the step times plus each horizon of ``PLAN_HORIZONS_S`` (held at its last value past the end
of the log). A camera that starts late or stops early against the other by more than one frame
period, or a robot log that does not cover the cameras' span, is refused.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from prefail_jax.ingest.episode import Annotation, Episode, RecordingError
from prefail_jax.perception.features import PLAN_HORIZONS_S


@dataclasses.dataclass(frozen=True)
class Aligned:
    """An episode on its step time line (T steps)."""

    time: np.ndarray  # (T,) float64 s, the later stamp of each pair
    top: np.ndarray  # (T,) int index of the top camera's frame
    side: np.ndarray  # (T,) int index of the side camera's frame
    gap: np.ndarray  # (T,) float64 s, |top stamp - side stamp|
    joint_pos: np.ndarray  # (T, 6) rad
    joint_vel: np.ndarray  # (T, 6) rad/s
    tcp: np.ndarray | None  # (T, 3) m
    plan: np.ndarray | None  # (T, 6 * len(PLAN_HORIZONS_S)) rad/s
    dropped: int  # camera frames without a partner within max_gap_s


def resample(t: np.ndarray, stamps: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(len(t), C) ``values`` (J, C) sampled at ``stamps`` (J,), linearly interpolated at times ``t``
    (held at the ends)."""
    return np.stack([np.interp(t, stamps, values[:, k]) for k in range(values.shape[1])], 1)


def align(ep: Episode, max_gap_s: float | None = None) -> Aligned:
    """Pairs the cameras and resamples the arm; raises ``RecordingError`` naming ``ep`` on a gap in cover."""
    top, side, joints = ep.top.stamps, ep.side.stamps, ep.joints.stamps
    period = float(np.median(np.diff(top)))
    limit = max(period, float(np.median(np.diff(side))))
    if abs(top[0] - side[0]) > limit:
        late, early = ("side", "top") if side[0] > top[0] else ("top", "side")
        raise RecordingError(f"{ep.name}: camera {late} starts at {max(top[0], side[0]):.3f} s, camera {early} at "
                             f"{min(top[0], side[0]):.3f} s; trim the recording to the span both cameras cover")
    if abs(top[-1] - side[-1]) > limit:
        short, full = ("side", "top") if side[-1] < top[-1] else ("top", "side")
        raise RecordingError(f"{ep.name}: camera {short} stops at {min(top[-1], side[-1]):.3f} s, camera {full} at "
                             f"{max(top[-1], side[-1]):.3f} s; trim the recording to the span both cameras cover")
    gap_limit = 0.5 * period if max_gap_s is None else float(max_gap_s)
    j = np.clip(np.searchsorted(side, top), 1, side.size - 1)
    j = np.where(np.abs(side[j - 1] - top) <= np.abs(side[j] - top), j - 1, j)
    gap = np.abs(side[j] - top)
    keep = gap <= gap_limit
    i = np.flatnonzero(keep)
    if i.size < 2:
        raise RecordingError(f"{ep.name}: fewer than 2 camera frames pair within {gap_limit * 1e3:.1f} ms")
    t = np.maximum(top[i], side[j[i]])
    if t[0] < joints[0] - period or t[-1] > joints[-1] + period:
        raise RecordingError(f"{ep.name}: the joint states cover {joints[0]:.3f}-{joints[-1]:.3f} s, the cameras "
                             f"{t[0]:.3f}-{t[-1]:.3f} s")
    arm = ep.joints
    plan = None
    if arm.target_velocity is not None:
        plan = np.concatenate([resample(t + h, joints, arm.target_velocity) for h in PLAN_HORIZONS_S], 1)
    return Aligned(time=t, top=i, side=j[i], gap=gap[i], joint_pos=resample(t, joints, arm.position),
                   joint_vel=resample(t, joints, arm.velocity),
                   tcp=None if arm.tcp is None else resample(t, joints, arm.tcp), plan=plan,
                   dropped=int((~keep).sum()))


def annotated_frames(name: str, ann: Annotation, time: np.ndarray) -> tuple[int, int, int]:
    """(t0, t_stop, t_fail) as step indices (t_stop, t_fail -1 where absent): t0 and t_fail at the first
    step at or after them, t_stop at the last step at or before it, each within a quarter of a frame
    period (stamps and annotations rounded differently). An annotation outside the episode's time line
    is refused."""
    n = time.size
    tol = 0.25 * float(np.median(np.diff(time))) if ann.unit == "s" else 0.0
    lo, hi = (time[0], time[-1]) if ann.unit == "s" else (0, n - 1)
    for key in ("t0", "t_stop", "t_fail"):
        value = getattr(ann, key)
        if value is not None and not lo - tol <= value <= hi + tol:
            unit = "s" if ann.unit == "s" else " (frame)"
            raise RecordingError(f"{name}: annotation {key}={value:g}{unit} lies outside the episode "
                                 f"({lo:g}-{hi:g}{unit})")

    def index(value, after):
        if value is None:
            return -1
        if ann.unit == "frame":
            return int(round(value))
        return int(np.searchsorted(time, value - tol) if after else np.searchsorted(time, value + tol) - 1)

    t0, t_stop, t_fail = index(ann.t0, True), index(ann.t_stop, False), index(ann.t_fail, True)
    if t_fail >= 0 and (t_fail <= t0 or t_stop >= t_fail):
        raise RecordingError(f"{name}: on the camera time line t0, t_stop, t_fail fall on steps {t0}, {t_stop}, "
                             f"{t_fail}: annotate them at least one frame apart")
    return t0, (max(t_stop, t0) if t_stop >= 0 else -1), t_fail
