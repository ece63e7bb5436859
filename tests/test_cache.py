"""The persistent compilation cache: on by default where PREFAIL_JAX_CACHE says, off on request."""

import os
import subprocess
import sys

SCRIPT = """
import jax, jax.numpy as jnp, prefail_jax
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)  # cache even this tiny program
print(prefail_jax.COMPILATION_CACHE)
print(float(jax.jit(lambda x: jnp.sin(x) * 3.0 + 1.0)(jnp.arange(7.0)).sum()))
"""


def _run(env_value, tmp_path):
    env = {**os.environ, "PREFAIL_JAX_CACHE": env_value}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True,
                         check=True, cwd=tmp_path)
    return out.stdout.split()


def test_cache_directory_fills_and_can_be_turned_off(tmp_path):
    cache = tmp_path / "xla"
    where, value = _run(str(cache), tmp_path)
    assert where == str(cache) and cache.is_dir() and any(cache.iterdir())
    entries = sorted(p.name for p in cache.iterdir())
    assert _run(str(cache), tmp_path) == [where, value]  # a second process: same answer, from the cache
    assert sorted(p.name for p in cache.iterdir()) == entries  # nothing new was compiled
    where, _ = _run("off", tmp_path)
    assert where == "None"
