"""What one recorded episode of a real robot cell holds, before alignment (the readers' output).

Times are seconds on one clock (the recording's); images are RGB as recorded; masks, where the user
brings them, are per-pixel labels of the same size as the images.
"""

from __future__ import annotations

import dataclasses

import numpy as np

MASK_LABELS = {"background": 0, "carrier": 1, "object": 2}
"""The label values of a mask (the renderer's convention, ``features/masks.npy``)."""


class RecordingError(ValueError):
    """A recording or its annotation is unusable; the message names the episode and the problem."""


@dataclasses.dataclass(frozen=True)
class CameraStream:
    """One camera of one episode."""

    stamps: np.ndarray  # (T,) float64 s, strictly increasing
    images: np.ndarray  # (T, H, W, 3) uint8 RGB
    masks: np.ndarray | None = None  # (T, H, W) uint8 labels (MASK_LABELS), or None: segment the images


@dataclasses.dataclass(frozen=True)
class JointStream:
    """The arm's state as the controller logged it (UR RTDE: 125-500 Hz)."""

    stamps: np.ndarray  # (J,) float64 s, strictly increasing
    position: np.ndarray  # (J, 6) rad, actual_q
    velocity: np.ndarray  # (J, 6) rad/s, actual_qd
    tcp: np.ndarray | None = None  # (J, 3) m, actual_TCP_pose[:3] (tool centre point in the base frame)
    target_velocity: np.ndarray | None = None  # (J, 6) rad/s, target_qd: the program's reference (plan)


@dataclasses.dataclass(frozen=True)
class Annotation:
    """When the motion starts (t0), the latest frame an e-stop still saves the object (t_stop) and when
    it falls (t_fail); a success has neither. ``unit`` is ``s`` (on the recording's clock) or ``frame``
    (index of the aligned step, before t0 is cut)."""

    t0: float
    t_stop: float | None = None  # None for a success, or for a failure no e-stop could prevent
    t_fail: float | None = None  # None for a success
    unit: str = "s"

    @property
    def failed(self) -> bool:
        return self.t_fail is not None


@dataclasses.dataclass(frozen=True)
class Episode:
    name: str
    top: CameraStream
    side: CameraStream
    joints: JointStream
    annotation: Annotation


def check_stamps(name: str, what: str, stamps: np.ndarray) -> np.ndarray:
    """``stamps`` as float64 (n,), or a ``RecordingError`` if not finite and strictly increasing."""
    stamps = np.asarray(stamps, np.float64)
    if stamps.ndim != 1 or stamps.size < 2:
        raise RecordingError(f"{name}: {what} has {stamps.size} time stamps; expected a series of at least 2")
    if not np.all(np.isfinite(stamps)):
        raise RecordingError(f"{name}: {what} has non-finite time stamps")
    bad = np.flatnonzero(np.diff(stamps) <= 0)
    if bad.size:
        i = int(bad[0])
        raise RecordingError(f"{name}: {what} time stamps are not increasing at sample {i + 1} "
                             f"({stamps[i]:.6f} s then {stamps[i + 1]:.6f} s)")
    return stamps


def check_episode(ep: Episode) -> None:
    """Shapes, dtypes and time stamps of every stream, and masks of the images' size."""
    for cam_name in ("top", "side"):
        cam = getattr(ep, cam_name)
        check_stamps(ep.name, f"camera {cam_name}", cam.stamps)
        if cam.images.ndim != 4 or cam.images.shape[-1] != 3 or cam.images.dtype != np.uint8:
            raise RecordingError(f"{ep.name}: camera {cam_name} images must be (T, H, W, 3) uint8, got "
                                 f"{cam.images.dtype}{cam.images.shape}")
        if cam.images.shape[0] != cam.stamps.size:
            raise RecordingError(f"{ep.name}: camera {cam_name} has {cam.images.shape[0]} images and "
                                 f"{cam.stamps.size} time stamps")
        if cam.masks is not None and cam.masks.shape != cam.images.shape[:3]:
            raise RecordingError(f"{ep.name}: camera {cam_name} masks are {cam.masks.shape[1:]} (or "
                                 f"{cam.masks.shape[0]} of them), the images {cam.images.shape[1:3]} "
                                 f"({cam.images.shape[0]})")
    j = ep.joints
    check_stamps(ep.name, "joint states", j.stamps)
    for field in ("position", "velocity", "target_velocity"):
        arr = getattr(j, field)
        if arr is not None and (arr.shape != (j.stamps.size, 6) or not np.all(np.isfinite(arr))):
            raise RecordingError(f"{ep.name}: joint {field} must be ({j.stamps.size}, 6) finite, got {arr.shape}")
    if j.tcp is not None and j.tcp.shape != (j.stamps.size, 3):
        raise RecordingError(f"{ep.name}: TCP positions must be ({j.stamps.size}, 3), got {j.tcp.shape}")
