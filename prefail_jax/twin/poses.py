"""Poses of the object on the carrier, as the twin filter compares and moves them (numpy, float64 unless said).

Quaternions are wxyz. A pose on the carrier (``on_carrier``) is (..., 7): the place in the carrier's frame (m),
then the orientation relative to the carrier; a seen pose (``seen_poses``) is (..., 9): the place, then the
object's body x and z axes in the carrier's frame (its heading and tilt).
"""

from __future__ import annotations

import numpy as np

from prefail_jax.sim.world import in_frame, rotate


def quat_product(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., 4) the Hamilton products of quaternions ``a`` and ``b`` (..., 4), wxyz; shapes broadcast."""
    aw, av, bw, bv = a[..., :1], a[..., 1:], b[..., :1], b[..., 1:]
    return np.concatenate([aw * bw - np.sum(av * bv, -1, keepdims=True), aw * bv + bw * av + np.cross(av, bv)], -1)


def quat_conj(q: np.ndarray) -> np.ndarray:
    """(..., 4) the conjugates of quaternions (..., 4), wxyz, in their dtype: the inverse rotations of unit ones."""
    return q * np.array([1.0, -1.0, -1.0, -1.0], q.dtype)


def quat_rotvec(q: np.ndarray) -> np.ndarray:
    """(..., 3) the rotation vectors (rad) of unit quaternions (..., 4), wxyz: the shorter way round."""
    q = np.where(q[..., :1] < 0, -q, q)
    norm = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    return 2.0 * np.arctan2(norm, q[..., :1]) * q[..., 1:] / np.maximum(norm, 1e-12)


def turned(quat: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    """(M, 4) the unit quaternions ``quat`` (M, 4), wxyz, turned by the world-frame rotation vectors
    ``rotvec`` (M, 3) (rad): an orientation seen with that error."""
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    turn = np.concatenate([np.cos(angle / 2), rotvec / np.maximum(angle, 1e-12) * np.sin(angle / 2)], -1)
    out = quat_product(turn, quat)
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def swing_twist(rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit quaternions ``rotation`` (M, 4), wxyz, split into a swing about a horizontal axis after a twist about
    z (the carrier's normal): ``rotation`` = swing * twist, both (M, 4); the twist is the identity where the
    rotation turns z upside down (no twist defined)."""
    twist = rotation * np.array([1.0, 0.0, 0.0, 1.0])
    norm = np.linalg.norm(twist, axis=-1, keepdims=True)
    twist = np.where(norm > 1e-9, twist / np.maximum(norm, 1e-12), np.array([1.0, 0.0, 0.0, 0.0]))
    return quat_product(rotation, quat_conj(twist)), twist


def seen_poses(rollout, frames: np.ndarray) -> np.ndarray:
    """(..., 9) the object in the carrier's frame at ``frames`` (rows, frame) of a rollout: its position (m),
    then its body x and z axes (unit vectors: its yaw and tilt)."""
    rows = np.arange(frames.shape[0])[:, None]
    pick = lambda x: np.asarray(x)[rows, frames]
    qc, qo = pick(rollout.carrier_quat), pick(rollout.object_quat)
    unit = lambda i: np.broadcast_to(np.eye(3, dtype=qo.dtype)[i], qo.shape[:-1] + (3,))
    axes = [in_frame(qc, 0.0, np.asarray(rotate(qo, unit(i)))) for i in (0, 2)]
    return np.concatenate([np.asarray(in_frame(qc, pick(rollout.carrier_pos), pick(rollout.object_pos)))]
                          + [np.asarray(a) for a in axes], axis=-1)


def pose_loglik(pred: np.ndarray, seen: np.ndarray, sigma_m: float, sigma_rad: float) -> np.ndarray:
    """(...,) Gaussian log-likelihood of predicted poses (..., 9) against seen ones (broadcast; ``seen_poses``):
    the position per axis with ``sigma_m``, the axes' differences (about the angle, small) with ``sigma_rad``
    (``inf``: the orientation unused)."""
    ll = -0.5 * np.sum((pred[..., :3] - seen[..., :3]) ** 2, -1) / sigma_m ** 2
    return ll - 0.5 * np.sum((pred[..., 3:] - seen[..., 3:]) ** 2, -1) / sigma_rad ** 2


def on_carrier(carrier_pos: np.ndarray, carrier_quat: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(..., 7) world poses ``pose`` (..., 7: position (m), wxyz) in the frame of the carrier at ``carrier_pos``
    (..., 3), ``carrier_quat`` (..., 4): place, then orientation."""
    place = np.asarray(in_frame(np.float32(carrier_quat), np.float32(carrier_pos), np.float32(pose[..., :3])),
                       np.float64)
    return np.concatenate([place, quat_product(quat_conj(np.float64(carrier_quat)), pose[..., 3:])], -1)


def nudged(own: np.ndarray, seen: np.ndarray, shares) -> np.ndarray:
    """(M, 7) poses (place, wxyz; ``on_carrier``'s) moved from each hypothesis's ``own`` (M, 7) towards the ``seen``
    (M, 7) by ``shares`` (a number or (6,): per axis of the carrier's frame, ``StateGains.nudge_shares``; 0: its
    own, 1: the seen one); the seen one where it has none (NaN). The place moves linearly; the orientation along
    that share of the rotation from its own to the seen one where the tilt's and the heading's shares agree, else
    by the tilt's share of that rotation's swing (about a horizontal axis) after the heading's share of its twist
    (about the carrier's normal): with the tilt's share 0 it only turns about the normal, keeping its contact."""
    shares = np.broadcast_to(np.asarray(shares, np.float64), (6,))
    if shares[3] != shares[4]:
        raise ValueError(f"nudged: the tilt's shares about x and y must agree (got {shares[3]}, {shares[4]})")
    own = np.where(np.isfinite(own).all(-1, keepdims=True), own, seen)
    place = own[:, :3] + shares[:3] * (seen[:, :3] - own[:, :3])
    rotation = quat_product(seen[:, 3:], quat_conj(own[:, 3:]))  # from its own orientation to the seen one
    if shares[3] == shares[5]:
        return np.concatenate([place, turned(own[:, 3:], shares[3] * quat_rotvec(rotation))], -1)
    swing, twist = swing_twist(rotation)
    turn = turned(turned(own[:, 3:], shares[5] * quat_rotvec(twist)), shares[3] * quat_rotvec(swing))
    return np.concatenate([place, turn], -1)


def seen_relative(rollout, frames: np.ndarray, noise: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The object as seen in the carrier's frame at ``frames`` (N, G) of a rollout, with the seen state's
    error ``noise`` (N, G, 6; ``restart_step``'s): its place (N, G, 3) (m) and orientation (N, G, 4) (wxyz)."""
    rows = np.arange(frames.shape[0])[:, None]
    pick = lambda x: np.asarray(x, np.float64)[rows, frames]
    qo = pick(rollout.object_quat)
    qo = turned(qo.reshape(-1, 4), noise[..., 3:].reshape(-1, 3)).reshape(qo.shape)
    rel = on_carrier(pick(rollout.carrier_pos), pick(rollout.carrier_quat),
                     np.concatenate([pick(rollout.object_pos) + noise[..., :3], qo], -1))
    return rel[..., :3], rel[..., 3:]


def seen_motion(rollout, grid: np.ndarray, span: int, noise: np.ndarray, before: np.ndarray,
                dt: float) -> np.ndarray:
    """(N, G, 6) the object's motion on the carrier at each grid frame as the cameras see it: the backward
    difference over ``span`` frames of its seen place (m/s), then the rotation between its seen orientations
    (rad/s), both in the carrier's frame; 0 at frame 0 (it starts at rest).

    Args:
      grid: (G,) the frames; noise: (N, G, 6) the seen state's error at each (``restart_step``); before:
        (N, G, 6) the error of the sight ``span`` frames earlier (an independent draw).
    """
    now = np.broadcast_to(grid, (noise.shape[0], grid.size))
    then = np.maximum(now - span, 0)
    (p1, q1), (p0, q0) = seen_relative(rollout, now, noise), seen_relative(rollout, then, before)
    steps = np.maximum(now - then, 1)[..., None] * dt
    motion = np.concatenate([p1 - p0, quat_rotvec(quat_product(q1, quat_conj(q0)))], -1) / steps
    return np.where((now > then)[..., None], motion, 0.0)
