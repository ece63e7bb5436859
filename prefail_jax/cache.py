"""JAX's persistent compilation cache, on by default in a user cache directory.

MJX programs take tens of seconds to a minute to compile (a labeller per shape bucket, the training
step); with the cache a second run of the same configuration loads them from disk instead. Importing
``prefail_jax`` calls ``enable()``:

- ``PREFAIL_JAX_CACHE=off`` (or ``0``, ``false``, ``no``) turns it off;
- ``PREFAIL_JAX_CACHE=DIR`` puts it in DIR;
- otherwise ``$XDG_CACHE_HOME/prefail_jax/xla`` (``~/.cache/prefail_jax/xla``);
- a cache directory already set through JAX (``JAX_COMPILATION_CACHE_DIR`` or ``jax.config``) is kept.

Only programs that took at least ``MIN_COMPILE_S`` to compile are written. The cache is trusted code:
keep it in a directory only you can write (JAX's documentation, "Persistent compilation cache").
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

ENV = "PREFAIL_JAX_CACHE"
OFF = ("0", "off", "false", "no")
MIN_COMPILE_S = 1.0


def default_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "prefail_jax" / "xla"


def enable(path: str | os.PathLike | None = None) -> Path | None:
    """Turns the cache on (``path``, else as the module docstring says); returns its directory, or
    None where it is off."""
    setting = os.environ.get(ENV, "").strip()
    if path is None and setting.lower() in OFF:
        return None
    current = jax.config.jax_compilation_cache_dir
    if path is None and current:
        return Path(current)
    target = Path(path or setting or default_dir())
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError:  # a read-only home: run without the cache rather than fail
        return None
    jax.config.update("jax_compilation_cache_dir", str(target))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
    return target
