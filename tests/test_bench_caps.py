"""benchmarks/bench_label_device.py's solver caps (``--compare-caps``, solver_levers.py's ``--caps``)."""

import importlib.util
from pathlib import Path

import pytest

from prefail_jax.sim import SimConfig

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
SPEC = importlib.util.spec_from_file_location("bench_label_device", BENCH / "bench_label_device.py")
bench = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(bench)


def test_a_cap_sets_both_solver_iteration_counts_of_the_physics():
    cfg = SimConfig().with_overrides(bench.cap_overrides("20/10"))
    assert (cfg.physics.solver_iterations, cfg.physics.ls_iterations) == (20, 10)
    default = SimConfig().physics
    assert bench.cap_overrides(f"{default.solver_iterations}/{default.ls_iterations}") == {
        "physics.solver_iterations": 4, "physics.ls_iterations": 6}


@pytest.mark.parametrize("cap", ["20", "20/", "0/6", "4/6/1", "a/b", "-1/6"])
def test_a_cap_not_written_s_slash_l_is_refused_with_the_form_it_needs(cap):
    with pytest.raises(ValueError, match="S/L"):
        bench.cap_overrides(cap)


def test_the_cli_refuses_a_bad_cap_before_any_work(capsys):
    with pytest.raises(SystemExit):
        bench.parse_args(["--compare-caps", "20/20", "x"])
    assert "not 'x'" in capsys.readouterr().err
