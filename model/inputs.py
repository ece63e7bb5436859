"""Every input the risk network can read, in one table.

The network (which branch reads it), the training windows (where its frames come from), the predictor
(the shapes it checks), the evaluation and the checkpoints (``ModelConfig.inputs`` names the ones a
run used) all read ``SCHEMA``; adding an input means adding one row here and writing its array.

Sources:

- ``features``: ``features/<name>.npy`` of the dataset, (F, *shape) (``prefail_jax.perception.features``);
- ``frames``: ``frames/<name>.npy`` of the dataset, (F, *shape) (``prefail_jax.labeling``);
- ``predictions``: the predictor's own risks of the previous m - 1 frames (ground truth, perturbed,
  in training).

Branches (paper Fig. 2, extended): ``image`` is E1 (the CNN), ``observation`` is E2 (MLP over what the
cameras tell), ``state`` is E3 (MLP over the robot, the plan, privileged state and past risks).
"""

from __future__ import annotations

import dataclasses

@dataclasses.dataclass(frozen=True)
class InputSpec:
    name: str
    source: str  # "features", "frames" or "predictions"
    shape: tuple[int, ...]  # per frame; images: (2, size, size, 3) with size = 0 as a placeholder
    dtype: str  # "uint8" or "float32"
    branch: str  # "image" (E1), "observation" (E2) or "state" (E3)
    doc: str

    @property
    def size(self) -> int:
        """Values per frame (numeric inputs)."""
        n = 1
        for s in self.shape:
            n *= s
        return n

    def frame_shape(self, image_size: int) -> tuple[int, ...]:
        return (2, image_size, image_size, 3) if self.name == "images" else self.shape


SCHEMA: dict[str, InputSpec] = {s.name: s for s in (
    InputSpec("images", "features", (2, 0, 0, 3), "uint8", "image",
              "RGB of the top and side camera"),
    InputSpec("motion", "features", (6,), "float32", "observation",
              "relative motion of the object against the carrier since t0 by 2D ICP, per camera "
              "[angle (rad), tu, tv (px)]"),
    InputSpec("rel_pose", "features", (10,), "float32", "observation",
              "relative pose from the contours, per camera: object centroid offset in the carrier's "
              "principal axes normalised by its half extents (u, v; +-1 at the edges), the margin to the "
              "nearest edge (1 - max |u|, |v|), sin and cos of twice the relative principal-axis angle"),
    InputSpec("rel_size", "features", (6,), "float32", "observation",
              "the object's size against the carrier's from the contours, per camera: RMS extents along the "
              "object outline's principal axes over the square root of the carrier outline's area (major, "
              "minor) and the area ratio (beyond the paper; what the cameras tell of the hidden size)"),
    InputSpec("plan", "features", (36,), "float32", "state",
              "the robot program's reference joint velocities (rad/s) at t + h, 6 joints x h in "
              "perception.features.PLAN_HORIZONS_S "
              "(beyond the paper; policy-agnostic: from the planned motion the controller executes)"),
    InputSpec("carrier_plan", "features", (66,), "float32", "state",
              "what the planned motion does to the carrier at t + h for h in "
              "perception.features.CARRIER_HORIZONS_S (11 x 6), in the "
              "carrier's frame: specific force (acceleration minus gravity, in g) and angular velocity "
              "(rad/s) (beyond the paper; policy-agnostic: the robot program through the arm's kinematics)"),
    InputSpec("carrier_stop", "features", (48,), "float32", "state",
              "the same along the braking path if the e-stop were pressed now, at STOP_HORIZONS_S (8 x 6) after "
              "it (beyond the paper: the robot's documented stop behaviour, what t_stop asks about)"),
    InputSpec("slip_bound", "features", (4,), "float32", "state",
              "what the slip seen so far tells about the hidden friction (beyond the paper; observable): the "
              "largest lateral-to-normal specific-force ratio of the plan while the object was still, the "
              "smallest at a slip onset (3 before any), slipped yet, share of frames slipping; slip is a "
              "change of the relative motion's translation between frames over a camera's threshold "
              "(perception.slip.SLIP_PIXELS: the top camera's 0.1 px at 64 px for motion at the centroid)"),
    InputSpec("seen_place", "features", (7,), "float32", "state",
              "where both calibrated cameras place the object on the carrier (beyond the paper; observable with "
              "the cameras' calibration and the arm's kinematics): position (m) and velocity (m/s) in the "
              "carrier's frame, margins to the panel's edges (perception.place)"),
    InputSpec("seen_slide", "features", (8,), "float32", "state",
              "the sliding-block forecast of slide from seen_place at a nominal friction "
              "(perception.place.PRIOR_FRICTION) in place of the true state and friction (beyond the paper)"),
    InputSpec("seen_slide_range", "features", (16,), "float32", "state",
              "seen_slide's forecast at the ends of the task's friction range (perception.place.FRICTION_RANGE: "
              "0.45 and 1.0), how far the object would go if it held worse or better than the prior (beyond the "
              "paper; experiment log row 59)"),
    InputSpec("slide", "features", (8,), "float32", "state",
              "PRIVILEGED (true place, velocity and friction): a sliding-block forecast of the object along "
              "the plan (1.5 s) and along an e-stop pressed now (0.6 s), per branch the least margin to the "
              "edges on the way, the displacement at the end over the half size (x, y), the share of steps "
              "sliding (perception.features.slide_features)"),
    InputSpec("object_state", "features", (14,), "float32", "state",
              "PRIVILEGED simulator state (ceilings only): object position (m) and velocity (m/s) in the "
              "carrier frame, margins to the panel edges (fraction of the half size), gravity direction "
              "in the carrier frame, the object's up axis in the carrier frame"),
    InputSpec("physics_params", "features", (9,), "float32", "state",
              "PRIVILEGED scenario constants (ceilings only): object-panel friction, object mass (kg), COM "
              "offset (m, 3), object half size (m, 3), panel half size along x over y"),
    InputSpec("ee_pos", "frames", (3,), "float32", "state", "end-effector (flange) position (m)"),
    InputSpec("joint_pos", "frames", (6,), "float32", "state", "joint angles (rad)"),
    InputSpec("joint_vel", "frames", (6,), "float32", "state", "joint speeds (rad/s)"),
    InputSpec("past_risk", "predictions", (), "float32", "state", "own risks of the previous m - 1 frames"),
)}

PAPER_INPUTS = ("images", "motion", "past_risk", "ee_pos", "joint_pos", "joint_vel")
"""The paper's inputs (Fig. 2), the default."""

def numeric() -> tuple[str, ...]:
    """Numeric per-frame inputs, standardised with the training split's statistics, in schema order
    (read at call time: ``register`` may have added some)."""
    return tuple(n for n, s in SCHEMA.items() if s.source in ("features", "frames") and s.dtype == "float32")


def register(spec: InputSpec) -> None:
    """Adds an input of your own to ``SCHEMA`` (after the built-in rows): a per-frame float32 array in
    ``features/<name>.npy`` or ``frames/<name>.npy`` that an MLP branch reads. Every process that trains on
    it or loads a checkpoint that reads it must register it the same way, in the same order (a checkpoint
    records its branches' input order and refuses another). Raises ``ValueError`` on a taken name or an
    unknown source, dtype or branch."""
    if spec.name in SCHEMA:
        raise ValueError(f"input {spec.name!r} is already in the schema")
    mlp = spec.branch in ("observation", "state")
    if spec.source not in ("features", "frames") or spec.dtype != "float32" or not mlp:
        raise ValueError(f"input {spec.name!r}: a registered input is a float32 array of features or frames read "
                         f"by the observation or state branch; got source {spec.source!r}, dtype {spec.dtype!r}, "
                         f"branch {spec.branch!r}")
    if not spec.shape or any(int(d) < 1 for d in spec.shape):
        raise ValueError(f"input {spec.name!r}: per-frame shape must have positive sizes, got {spec.shape}")
    SCHEMA[spec.name] = spec


def check_names(names) -> None:
    """Raises ``ValueError`` naming an input that is not in the schema."""
    unknown = [n for n in names if n not in SCHEMA]
    if unknown:
        raise ValueError(f"unknown inputs {unknown}; known: {sorted(SCHEMA)}")


def in_branch(names, branch: str) -> tuple[str, ...]:
    """The inputs of ``names`` that ``branch`` reads, in schema order (past risks excluded)."""
    return tuple(n for n in SCHEMA if n in names and SCHEMA[n].branch == branch and n != "past_risk")


def per_frame(names) -> tuple[str, ...]:
    """The inputs of ``names`` read per frame from the dataset (everything but past risks), in schema order."""
    return tuple(n for n in SCHEMA if n in names and SCHEMA[n].source != "predictions")
