"""The particle-filter twin (``prefail_jax.twin``) scored like the network: a simulated robot's sights and
readings of a dataset's scenarios, its forecast, the alarm rule picked on one split and scored causally on
another with the paper's metrics (``metrics``)."""

from __future__ import annotations

import jax
import numpy as np

from prefail_jax.evaluation.metrics import classify, summarize
from prefail_jax.sim.config import SimConfig
from prefail_jax.sim.simulator import Simulator
from prefail_jax.twin import TwinConfig, forecast, rule_alarms, simulated_robot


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


def evaluate_twin(data, twin: TwinConfig, key: jax.Array, pick: str = "val", split: str = "test", limit: int = 0,
                  progress: bool = True) -> dict:
    """The twin's alarm rule picked on ``pick`` (highest precision, then accuracy) and scored on ``split``, both
    on their first ``limit`` trajectories (0: all); split i's draws (the robot's sights and readings, then the
    filter's own) from ``fold_in(key, i)``.

    Returns:
      ``rule`` the picked rule's name, ``picked`` its metrics on ``pick``, ``overall`` on ``split``, ``rules``
      (split -> every rule's metrics), ``differ`` (split -> re-simulated outcomes not the labels').
    """
    if pick == split:
        raise ValueError("evaluate_twin: the rule is picked on one split and scored on another")
    sim = Simulator(SimConfig.from_dict(data.manifest["sim"]), "native")
    parts = {s: twin_split(data, s, twin, jax.random.fold_in(key, i), limit, sim, progress)
             for i, s in enumerate((pick, split))}
    on_pick = parts[pick]["rules"]
    rule = max(on_pick, key=lambda name: (on_pick[name]["precision"], on_pick[name]["accuracy"]))
    return {"rule": rule, "picked": on_pick[rule], "overall": parts[split]["rules"][rule],
            "rules": {s: p["rules"] for s, p in parts.items()}, "differ": {s: p["differ"] for s, p in parts.items()}}
