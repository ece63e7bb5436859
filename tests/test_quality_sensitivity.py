"""benchmarks/quality.py's sensitivity table (log row 90): the changes it makes are the sizes it names."""

import importlib.util
from pathlib import Path

import numpy as np

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
SPEC = importlib.util.spec_from_file_location("quality", BENCH / "quality.py")
quality = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(quality)


def test_changed_scenarios_move_the_object_and_scale_the_friction_by_the_named_steps(native_batch):
    scn = native_batch[0]
    changed = quality.changed_scenarios(scn, seed=3)
    assert sorted(changed) == sorted(["object moved 1 mm", "object moved 0.0001 mm", "friction +0.01 (relative)",
                                      "friction +1e-07 (relative)"])
    assert [name for name, (_, rounding) in changed.items() if rounding] == ["object moved 0.0001 mm",
                                                                              "friction +1e-07 (relative)"]
    xy = np.asarray(scn.object_xy, np.float64)
    moved = np.asarray(changed["object moved 1 mm"][0].object_xy, np.float64) - xy
    np.testing.assert_allclose(np.linalg.norm(moved, axis=1), 1e-3, rtol=1e-4)  # 1 mm, each its own direction
    assert np.ptp(np.arctan2(moved[:, 1], moved[:, 0])) > 1.0
    tiny = np.asarray(changed["object moved 0.0001 mm"][0].object_xy, np.float64) - xy
    assert np.all(np.linalg.norm(tiny, axis=1) < 3e-7) and np.any(tiny != 0)  # float32 holds 0.1 um, roughly
    scaled = changed["friction +0.01 (relative)"][0]
    np.testing.assert_allclose(np.asarray(scaled.object_friction) / np.asarray(scn.object_friction), 1.01, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(scaled.panel_friction) / np.asarray(scn.panel_friction), 1.01, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(scaled.object_xy), np.asarray(scn.object_xy))  # one change at a time
