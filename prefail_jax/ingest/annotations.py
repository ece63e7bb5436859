"""Hand annotations of recorded episodes: one JSON or CSV file at the recording's root.

``annotations.json``: ``{"<episode>": {"t0": 0.4, "t_stop": 1.9, "t_fail": 2.3}, "<episode>": {"t0": 0.5,
"outcome": "success"}, ...}``; ``annotations.csv``: columns ``episode, outcome, t0, t_stop, t_fail`` (and
``unit``; empty cells for what a success lacks). ``unit`` is ``s`` (default: seconds on the recording's
clock) or ``frame`` (index of the aligned camera step). A failure no e-stop could prevent has
``t_stop`` null (it can never be a true positive). A folder recording may instead hold one
``annotation.json`` per episode with the same fields.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

from prefail_jax.ingest.episode import Annotation, RecordingError

UNITS = ("s", "frame")


def parse_annotation(name: str, raw: dict) -> Annotation:
    """One episode's annotation from its fields, checked (t0 < t_stop < t_fail, outcome consistent)."""
    def number(key):
        value = raw.get(key)
        if value in (None, ""):
            return None
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise RecordingError(f"{name}: annotation {key}={raw.get(key)!r} is not a number") from None
        if not math.isfinite(value) or value < 0:
            raise RecordingError(f"{name}: annotation {key}={value} must be finite and >= 0")
        return value

    unit = str(raw.get("unit") or "s")
    if unit not in UNITS:
        raise RecordingError(f"{name}: annotation unit {unit!r}; choose from {UNITS}")
    t0, t_stop, t_fail = number("t0"), number("t_stop"), number("t_fail")
    if t0 is None:
        raise RecordingError(f"{name}: annotation lacks t0 (the start of the motion)")
    outcome = str(raw.get("outcome") or ("failure" if t_fail is not None else "")).lower()
    if outcome not in ("success", "failure"):
        raise RecordingError(f"{name}: annotation outcome {outcome or 'missing'!r}; write 'success', or give t_fail")
    if outcome == "success":
        if t_fail is not None or t_stop is not None:
            raise RecordingError(f"{name}: a success has no t_stop or t_fail")
        return Annotation(t0=t0, unit=unit)
    if t_fail is None:
        raise RecordingError(f"{name}: a failure needs t_fail (when the object falls)")
    if t_fail <= t0 or (t_stop is not None and not t0 <= t_stop < t_fail):
        raise RecordingError(f"{name}: annotation needs t0 <= t_stop < t_fail, got t0={t0}, t_stop={t_stop}, "
                             f"t_fail={t_fail}")
    return Annotation(t0=t0, t_stop=t_stop, t_fail=t_fail, unit=unit)


def load_annotations(root: str | Path) -> dict[str, dict]:
    """Raw annotation fields per episode name from ``root/annotations.json`` or ``.csv`` ({} if neither)."""
    root = Path(root)
    if (root / "annotations.json").is_file():
        try:
            table = json.loads((root / "annotations.json").read_text())
        except json.JSONDecodeError as err:
            raise RecordingError(f"{root / 'annotations.json'}: not valid JSON ({err})") from None
        if not isinstance(table, dict):
            raise RecordingError(f"{root / 'annotations.json'}: expected an object keyed by episode name")
        return {str(k): v for k, v in table.items()}
    if (root / "annotations.csv").is_file():
        with open(root / "annotations.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        if rows and "episode" not in rows[0]:
            raise RecordingError(f"{root / 'annotations.csv'}: no 'episode' column")
        return {row["episode"]: row for row in rows}
    return {}


def annotation_for(name: str, table: dict[str, dict], folder: Path | None = None) -> Annotation:
    """The annotation of episode ``name``: its own ``annotation.json`` in ``folder`` if any, else the
    table's row; an episode without one is refused."""
    if folder is not None and (folder / "annotation.json").is_file():
        try:
            return parse_annotation(name, json.loads((folder / "annotation.json").read_text()))
        except json.JSONDecodeError as err:
            raise RecordingError(f"{name}: annotation.json is not valid JSON ({err})") from None
    if name not in table:
        raise RecordingError(f"{name}: no annotation (add it to annotations.json or annotations.csv at the "
                             f"recording's root: t0, and t_stop / t_fail or outcome 'success')")
    return parse_annotation(name, table[name])
