"""benchmarks/twin_network.py: the twin read causally at every frame, the fused rules on known answers."""

import importlib.util
import sys
from pathlib import Path

import numpy as np

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))  # twin_network imports twin_filter and twin_ceiling beside it
SPEC = importlib.util.spec_from_file_location("twin_network", BENCH / "twin_network.py")
twin_network = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(twin_network)


def two_trajectories() -> dict:
    """A failure (t_stop 10, 20 frames) whose one hypothesis foresees the fall from the restart at frame 6 on, and
    a success (30 frames) whose hypothesis foresees one at frame 12 only (restarts every 3 frames; look 9)."""
    grid = np.arange(0, 30, 3)
    fall_in = np.full((2, 1, grid.size), 10)
    fall_in[0, 0, 2:] = 5
    fall_in[1, 0, 4] = 2
    return {"fall_in": fall_in, "weight": np.ones((2, 1, grid.size)), "grid": grid, "length": np.array([20, 30]),
            "failed": np.array([True, False]), "t_stop": np.array([10, -1]), "pick": np.array([3, 7])}


def test_twin_frames_hold_the_latest_restart():
    run = two_trajectories()
    share = twin_network.twin_frames(run, 9, 30)
    np.testing.assert_array_equal(share[0], (np.arange(30) >= 6).astype(float))
    np.testing.assert_array_equal(share[1], ((np.arange(30) >= 12) & (np.arange(30) < 15)).astype(float))


def test_fused_rules_known_answers():
    run = two_trajectories()
    net = np.zeros((2, 30))
    net[0, 8:] = 0.9  # the network foresees the failure at frame 8 (in time) and never the success
    rows = twin_network.fused_rules(run, net, 9)
    both = rows["both: twin within 9 >= 0.5, network >= 0.5"]
    assert (both["TP"], both["TN"], both["FP-1"]) == (1, 1, 0), both  # the success's twin alarm is vetoed
    mean = rows["mean: (twin within 9 + network) / 2 >= 0.5"]
    assert (mean["TP"], mean["FP-1"]) == (1, 1), mean  # the twin's share alone reaches a mean of 0.5
    late = twin_network.fused_rules(run, np.where(np.arange(30) >= 12, 0.9, 0.0)[None].repeat(2, 0), 9)
    assert late["both: twin within 9 >= 0.5, network >= 0.5"]["FP-2"] == 1  # both agree only after t_stop
