"""The particle-filter twin (``prefail_jax.twin``) scored like the network: a simulated robot's sights and
readings of a dataset's scenarios, its forecast, the alarm rule picked on one split and scored causally on
another with the paper's metrics (``metrics``)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import numpy as np

from prefail_jax.evaluation.metrics import classify, summarize
from prefail_jax.evaluation.split import metrics_table
from prefail_jax.sim.config import SimConfig
from prefail_jax.sim.simulator import Simulator
from prefail_jax.predictor import to_json
from prefail_jax.twin import TwinConfig, forecast, paper_rule, rule_alarms, simulated_robot
from prefail_jax.twin.robot import PLACE_NOISE_MM, TILT_NOISE_DEG


def twin_split(data, split: str, twin: TwinConfig, key: jax.Array, limit: int = 0, sim: Simulator | None = None,
               progress: bool = True) -> dict:
    """Every alarm rule of the twin (``rule_alarms``) scored on the first ``limit`` trajectories of ``split``
    (0: all), the scenarios re-simulated here (C MuJoCo) and seen by ``simulated_robot``.

    Returns:
      ``rules`` (rule name -> the paper's metrics), ``alarms`` (rule name -> (N,) first alarm frames), ``index``
      (N,) the trajectories, ``differ`` how many re-simulated outcomes are not the labels' (another machine's
      MuJoCo build; 0 where the dataset was labelled).
    """
    sim = sim or Simulator(SimConfig.from_dict(data.manifest["sim"]), "native")
    index = data.split(split)[:limit or None]
    if index.size == 0:
        raise ValueError(f"twin_split: the {split} split of {data.path} is empty")
    tr = data.trajectories
    length, failed, t_stop = (np.asarray(tr[k])[index] for k in ("length", "failed", "t_stop"))
    scn = data.scenario.take(index)
    rollout = sim.rollout(scn)
    world, own = jax.random.split(key)
    seen, readings = simulated_robot(sim.cfg, scn, rollout, twin, world)
    fc = forecast(sim, scn, seen, length, readings, twin, own, desc=f"twin {split}" if progress else None)
    alarms = rule_alarms(fc, length, twin.look)
    rules = {name: summarize(classify(a, failed, t_stop), a, t_stop) for name, a in alarms.items()}
    differ = int(np.sum((np.asarray(rollout.fail_frame) >= 0) != failed.astype(bool)))
    return {"rules": rules, "alarms": alarms, "index": index, "differ": differ}


def evaluate_twin(data, twin: TwinConfig, key: jax.Array, pick: str | None = "val", split: str = "test",
                  limit: int = 0, progress: bool = True) -> dict:
    """The twin's alarm rule picked on ``pick`` (highest precision, then accuracy) and scored on ``split``, both
    on their first ``limit`` trajectories (0: all); ``pick`` None: the paper's rule (``paper_rule``), nothing
    picked and only ``split`` simulated. The draws (the robot's sights and readings, then the filter's own) of
    ``pick`` come from ``fold_in(key, 0)``, of ``split`` from ``fold_in(key, 1)``: ``split``'s figures for a
    rule are the same whether it was picked or fixed.

    Returns:
      ``rule`` the rule's name, ``picked`` its metrics on ``pick`` (None without), ``overall`` on ``split``,
      ``rules`` (split -> every rule's metrics), ``differ`` (split -> re-simulated outcomes not the labels').
    """
    if pick == split:
        raise ValueError("evaluate_twin: the rule is picked on one split and scored on another")
    sim = Simulator(SimConfig.from_dict(data.manifest["sim"]), "native")
    splits = ((pick, 0),) * (pick is not None) + ((split, 1),)
    parts = {s: twin_split(data, s, twin, jax.random.fold_in(key, i), limit, sim, progress) for s, i in splits}
    if pick is None:
        rule, picked = paper_rule(twin.look), None
    else:
        on_pick = parts[pick]["rules"]
        rule = max(on_pick, key=lambda name: (on_pick[name]["precision"], on_pick[name]["accuracy"]))
        picked = on_pick[rule]
    return {"rule": rule, "picked": picked, "overall": parts[split]["rules"][rule],
            "rules": {s: p["rules"] for s, p in parts.items()}, "differ": {s: p["differ"] for s, p in parts.items()}}


TITLE = "# Twin\n\n"
"""The head of ``twin.md`` (``write_twin``, ``read_twin``)."""


def twin_record(twin: TwinConfig, data) -> dict:
    """What names a scored twin in ``twin.json``, as JSON reads it back: ``config`` (``twin``'s fields) and
    ``dataset`` (the dataset's resolved path)."""
    return json.loads(to_json({"config": dataclasses.asdict(twin), "dataset": str(Path(data.path).resolve())}))


def write_twin(out: Path, result: dict, twin: TwinConfig, data, split: str, limit: int = 0) -> str:
    """Writes ``evaluate_twin``'s ``result`` as ``out/twin.md`` (what was run and the metrics table) and
    ``out/twin.json`` (the result and ``twin_record``); returns the Markdown's text, without its title."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pick = next((s for s in result["rules"] if s != split), None)
    scope = f"the first {limit} trajectories of each split" if limit else "every trajectory"
    how = f"rule picked on {pick}" if pick else "the paper's rule (no split picks it)"
    rows = ({f"{pick} (picked)": result["picked"]} if pick else {}) | {split: result["overall"]}
    text = (f"Particle-filter twin on {data.path} ({scope}; {twin.members} member(s) of {twin.particles} "
            f"hypotheses, a restart every {twin.stride} frames for {twin.look}, weighed by {twin.sights} sight(s) a "
            f"stride at {twin.sigma_mm:g} mm; sights {PLACE_NOISE_MM:g} mm / {TILT_NOISE_DEG:g} deg off, mass, "
            f"centre of mass and friction read {twin.known_error:g} / {twin.friction_error:g} off); {how}: "
            f"{result['rule']}\n\n" + metrics_table(rows)
            + "".join(f"\n\nnote: {n} re-simulated outcomes of {s} differ from its labels (another MuJoCo build)"
                      for s, n in result["differ"].items() if n) + "\n")
    (out / "twin.md").write_text(TITLE + text)
    (out / "twin.json").write_text(to_json({**result, **twin_record(twin, data)}))
    return text


def read_twin(out: Path, twin: TwinConfig, data) -> tuple[dict, str] | None:
    """What ``write_twin`` wrote in ``out`` for this ``twin`` and dataset: the result as JSON reads it back (with
    its ``twin_record``) and ``twin.md``'s text without its title; None where ``out`` holds no such twin."""
    out = Path(out)
    if not ((out / "twin.json").exists() and (out / "twin.md").exists()):
        return None
    done, record = json.loads((out / "twin.json").read_text()), twin_record(twin, data)
    if {k: done.get(k) for k in record} != record:
        return None
    return done, (out / "twin.md").read_text().removeprefix(TITLE)
