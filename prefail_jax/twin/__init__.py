"""The particle-filter twin (README "Identifying the constants as the robot goes"): C MuJoCo restarted along the
plan under hypotheses of the object's hidden constants, from the state a robot knows, weighted by the sights;
its risk is the weighted share of hypotheses that foresee a fall.

    from prefail_jax.twin import TwinConfig, forecast, seen_rollout
    seen = seen_rollout(sim.cfg, scn, joint_pos, joint_vel, object_pose)     # a robot's recordings
    fc = forecast(sim, scn, seen, length, readings, TwinConfig(members=3), jax.random.key(0))
    alarm = fc.first_alarm(length, horizon=45, share=0.8)

Modules: ``constants`` (the hypotheses' columns, prior and readings), ``poses`` (the object on the carrier),
``state`` (a restart's state as a robot knows it; the state filter's gains), ``filter`` (the filter, its config,
the forecast and its alarm rules), ``robot`` (a simulated robot's sights and readings, for scoring).
"""

from prefail_jax.twin.constants import GROUPS, PARAMS, read_constants, reading_params, true_params
from prefail_jax.twin.filter import (PAPER_SHARE, ROBOT_GAINS, RULE_SHARES, TwinConfig, TwinForecast, forecast,
                                     grid_alarms, paper_rule, rule_alarms, run_filter, seen_rollout)
from prefail_jax.twin.robot import simulated_robot
from prefail_jax.twin.state import VELOCITIES, StateGains

__all__ = ["GROUPS", "PAPER_SHARE", "PARAMS", "ROBOT_GAINS", "RULE_SHARES", "StateGains", "TwinConfig", "TwinForecast",
           "VELOCITIES", "forecast", "grid_alarms", "paper_rule", "read_constants", "reading_params", "rule_alarms",
           "run_filter", "seen_rollout", "simulated_robot", "true_params"]
