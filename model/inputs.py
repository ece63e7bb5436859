"""Every input the risk network can read, in one table (``inputs.toml``, beside this module).

The network (which branch reads it), the training windows (where its frames come from), the predictor
(the shapes it checks), the evaluation and the checkpoints (``ModelConfig.inputs`` names the ones a
run used) all read ``SCHEMA``; adding an input means adding one row to the table and writing its array.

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
import pathlib
import tomllib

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


SOURCES, DTYPES, BRANCHES = ("features", "frames", "predictions"), ("uint8", "float32"), ("image", "observation", "state")
TABLE = pathlib.Path(__file__).with_name("inputs.toml")
"""The built-in inputs, one ``[[input]]`` row each (name, source, shape, dtype, branch, doc)."""


def load_table(path: pathlib.Path = TABLE) -> dict[str, InputSpec]:
    """The inputs of a table like ``inputs.toml``, by name in the table's order. Raises ``ValueError``
    naming the row with a missing or unknown field, an unknown source, dtype or branch, a negative size
    or a repeated name."""
    with open(path, "rb") as f:
        rows = tomllib.load(f).get("input", [])
    fields = [f.name for f in dataclasses.fields(InputSpec)]
    specs: dict[str, InputSpec] = {}
    for i, row in enumerate(rows):
        where = f"{path.name}, input {i} ({row.get('name', '?')!r})"
        if sorted(row) != sorted(fields):
            raise ValueError(f"{where}: expected the fields {fields}, got {sorted(row)}")
        spec = InputSpec(**{**row, "shape": tuple(int(d) for d in row["shape"])})
        problems = [f"{k} {v!r} is not one of {ok}" for k, v, ok in (
            ("source", spec.source, SOURCES), ("dtype", spec.dtype, DTYPES), ("branch", spec.branch, BRANCHES))
            if v not in ok]
        problems += [f"shape {spec.shape} has a negative size"] * any(d < 0 for d in spec.shape)
        problems += ["the name is taken by an earlier row"] * (spec.name in specs)
        if problems:
            raise ValueError(f"{where}: " + "; ".join(problems))
        specs[spec.name] = spec
    return specs


SCHEMA: dict[str, InputSpec] = load_table()
"""Every input by name: ``inputs.toml``'s rows, then those ``register`` adds."""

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
