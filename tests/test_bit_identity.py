"""benchmarks/bit_identity.py, the refactor check of issue 18: the same builds compare identical, a
changed value, dtype or manifest field does not, and timings and extra arrays are not differences."""

import importlib.util
import json
import shutil
from pathlib import Path

import numpy as np

SPEC = importlib.util.spec_from_file_location("bit_identity", Path(__file__).resolve().parents[1] / "benchmarks" /
                                              "bit_identity.py")
bit_identity = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(bit_identity)


def test_bit_identity_finds_every_kind_of_difference(tmp_path):
    a = tmp_path / "a"
    (a / "frames").mkdir(parents=True)
    np.save(a / "frames" / "risk.npy", np.linspace(0, 1, 7, dtype=np.float32))
    (a / "manifest.json").write_text(json.dumps({"counts": {"trajectories": 3}, "wall_s": 1.5}))
    b = tmp_path / "b"
    shutil.copytree(a, b)
    (b / "manifest.json").write_text(json.dumps({"counts": {"trajectories": 3}, "wall_s": 9.0}))  # timing only
    np.save(b / "frames" / "new.npy", np.zeros(3))  # an array only one side has
    assert bit_identity.main([str(a), str(b)]) == 0
    assert bit_identity.compare(a, b)["frames/new.npy"] == "only in b"
    risk = np.load(b / "frames" / "risk.npy")
    risk[3] = np.nextafter(risk[3], 2.0)  # one ulp
    np.save(b / "frames" / "risk.npy", risk)
    assert bit_identity.compare(a, b)["frames/risk.npy"] == "DIFFERENT (values)"
    np.save(b / "frames" / "risk.npy", risk.astype(np.float64))
    assert bit_identity.compare(a, b)["frames/risk.npy"] == "DIFFERENT (float32(7,) against float64(7,))"
    arrays = {"motion": {"shape": [7, 6]}}
    assert bit_identity.compare_manifests({"arrays": arrays}, {"arrays": {**arrays, "plan": {"shape": [7, 36]}}}) \
        == "identical (arrays on one side only: plan)"  # a new feature's manifest entry
    assert bit_identity.compare_manifests({"arrays": arrays}, {"arrays": {"motion": {"shape": [7, 5]}}}) \
        == "DIFFERENT (manifest)"
    (b / "manifest.json").write_text(json.dumps({"counts": {"trajectories": 4}}))
    assert bit_identity.compare(a, b)["manifest.json"] == "DIFFERENT (manifest)"
    assert bit_identity.main([str(a), str(b)]) == 1
