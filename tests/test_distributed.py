"""Sharded and one-device runs agree: training, feature extraction and MJX rollouts over a 2-device
mesh (two host CPU devices in a separate process, as XLA's device count is fixed at start-up)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np


def test_sharded_runs_match_one_device(tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    script = Path(__file__).parent / "_sharded_check.py"
    proc = subprocess.run([sys.executable, str(script), str(tmp_path)], env=env, capture_output=True, text=True,
                          timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["devices"] == 2
    # Same global batch, data-parallel: the same loss curve up to float reduction order.
    np.testing.assert_allclose(out["loss_two"], out["loss_one"], rtol=2e-4, atol=1e-6)
    assert len(out["loss_two"]) == 3
    assert "data" in out["motion_sharding"]  # the motion came back split over the devices
    # ICP accumulated over frames amplifies float reassociation: jit and eager on one device differ by
    # about 0.02 px too.
    assert out["motion_max_diff"] < 0.05
    # MJX per device runs a differently shaped program: float differences of the solver, not outcomes.
    assert out["mjx_max_diff"] < 1e-3


def test_concurrently_keeps_the_order_runs_in_threads_and_reraises():
    import threading
    import time

    import pytest

    from prefail_jax.distributed import concurrently

    seen = set()

    def work(x):
        seen.add(threading.get_ident())
        time.sleep(0.05 * (3 - x))  # the first item finishes last
        return x * x

    assert concurrently(work, [0, 1, 2]) == [0, 1, 4]  # in the items' order, not the finishing order
    if (os.cpu_count() or 1) > 1:
        assert len(seen) > 1
    assert concurrently(work, []) == []

    def fails(x):
        if x == 1:
            raise ValueError("bucket 1")
        return x

    with pytest.raises(ValueError, match="bucket 1"):
        concurrently(fails, [0, 1, 2])
