import json
import subprocess
import sys
from pathlib import Path

import pytest

from prefail_jax.sim import load_batch
from prefail_jax.sim.cli import main


def test_cli_writes_a_loadable_batch(tmp_path, capsys):
    out = tmp_path / "batch"
    assert main(["--n", "6", "--out", str(out), "--backend", "native",
                 "--set", "physics.horizon_s=1.0"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["rollouts"] == 6 and summary["backend"] == "native"
    cfg, scn, rollout, meta = load_batch(out)
    assert cfg.physics.horizon_s == 1.0
    assert rollout.qpos.shape == (6, 30, 13) and scn.object_mass.shape == (6,)
    assert meta["summary"]["rollouts"] == 6
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left


@pytest.mark.parametrize("args, message", [
    (["--n", "0"], "--n must be at least 1"),
    (["--set", "object.mass=[-1, 1]"], "object.mass"),
    (["--set", "physics.bogus=1"], "unknown field 'bogus'"),
])
def test_cli_rejects_bad_input_and_writes_nothing(tmp_path, capsys, args, message):
    out = tmp_path / "batch"
    assert main(args + ["--out", str(out), "--backend", "native"]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists() and not list(tmp_path.iterdir())


def test_existing_output_is_never_overwritten(tmp_path, capsys):
    out = tmp_path / "batch"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["--n", "2", "--out", str(out), "--backend", "native",
                 "--set", "physics.horizon_s=0.5"]) == 2
    assert (out / "keep.txt").read_text() == "mine"


def test_module_entry_point_prints_help():
    res = subprocess.run([sys.executable, "-m", "prefail_jax.sim", "--help"], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0 and "--backend" in res.stdout


def test_load_batch_rejects_incomplete_directories(tmp_path, capsys):
    out = tmp_path / "batch"
    assert main(["--n", "2", "--out", str(out), "--backend", "native",
                 "--set", "physics.horizon_s=0.5"]) == 0
    (out / "rollout" / "qpos.npy").unlink()
    with pytest.raises(ValueError, match="missing rollout/qpos.npy"):
        load_batch(out)
    meta = json.loads((out / "batch.json").read_text())
    meta["schema_version"] = 99
    (out / "batch.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="schema version 99"):
        load_batch(out)
    with pytest.raises(FileNotFoundError, match="no batch.json"):
        load_batch(tmp_path)


def test_train_refuses_a_directory_that_is_not_a_dataset(tmp_path):
    """A half-copied dataset (no manifest.json) is named as such, and left untouched."""
    broken = tmp_path / "broken"
    (broken / "frames").mkdir(parents=True)
    (broken / "frames" / "time.npy").write_bytes(b"partial")
    out = subprocess.run([sys.executable, "train.py", "--dataset", str(broken), "--run", str(tmp_path / "run")],
                         capture_output=True, text=True, cwd=str(Path(__file__).resolve().parents[1]))
    assert out.returncode == 2
    assert "is not a dataset (no manifest.json" in out.stderr and "building dataset" not in out.stderr
    assert sorted(p.name for p in broken.rglob("*")) == ["frames", "time.npy"]
    assert not (tmp_path / "run").exists()


def test_evaluate_baselines_needs_a_dataset_and_refuses_a_broken_one(tmp_path):
    root = str(Path(__file__).resolve().parents[1])
    out = subprocess.run([sys.executable, "evaluate.py", "--baselines"], capture_output=True, text=True, cwd=root)
    assert out.returncode == 2 and "--baselines needs --dataset or --run" in out.stderr
    broken = tmp_path / "broken"
    broken.mkdir()
    out = subprocess.run([sys.executable, "evaluate.py", "--baselines", "--dataset", str(broken), "--out",
                          str(tmp_path / "out")], capture_output=True, text=True, cwd=root)
    assert out.returncode == 2 and "not a dataset" in out.stderr, out.stderr[-500:]
    assert not (tmp_path / "out").exists()


def test_both_defaults_of_train_py_build_and_read_only_what_a_robot_has():
    """train.py's per-machine defaults make valid configs (validated when built), and the accelerator's reads
    no privileged input: every input is a robot's or computed by the streaming predictor."""
    import importlib.util

    from prefail_jax.model.config import RunConfig
    from prefail_jax.model.inputs import SCHEMA
    from prefail_jax.predictor import CONTOUR_INPUTS

    spec = importlib.util.spec_from_file_location("train_cli", Path(__file__).resolve().parents[1] / "train.py")
    train = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(train)
    robot = {"images", "plan", "ee_pos", "joint_pos", "joint_vel", "past_risk"}  # what a live system logs
    for kind, default in train.DEFAULTS.items():
        cfg = RunConfig().with_overrides([f"train.epochs={default['epochs']}"] + default["set"])
        assert set(cfg.model.inputs) <= robot | set(CONTOUR_INPUTS), (kind, cfg.model.inputs)
        assert not any("PRIVILEGED" in SCHEMA[n].doc for n in cfg.model.inputs), kind
    accel = RunConfig().with_overrides(train.DEFAULTS["accelerator"]["set"])
    assert accel.model.window == 10 and accel.train.anticipation == 10 and "slip_bound" in accel.model.inputs
    # A recording has no camera calibration: the default goes on without the seen place, a simulated set keeps it.
    from types import SimpleNamespace

    assert set(train.CELL_INPUTS) <= set(accel.model.inputs)
    recording = SimpleNamespace(scenario=None, path=Path("rec"))
    kept = train.without_cell_inputs(accel, recording, {"motion": None}).model.inputs
    assert kept == tuple(n for n in accel.model.inputs if n not in train.CELL_INPUTS)
    assert train.without_cell_inputs(accel, SimpleNamespace(scenario=object(), path=Path("sim")), {}) is accel
