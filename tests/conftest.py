"""Shared test setup: one on-disk XLA compilation cache for each test process.

Many tests build configs that differ only in fields the compiled program does not see
(e.g. ``shield`` for ``init``), so identical programs recur under new Python closures;
the persistent cache compiles each distinct program once per process. It lives in a
temporary folder removed at exit and changes no result. Under ``pytest-xdist`` (``bash
run.sh test`` runs a worker per core, each taking whole test files) every worker has a
cache of its own: JAX writes a cache entry in place, so a worker could read another's
half-written one.

The backend starts here, with one CPU device, after ``jaxshield`` is imported (which
must come first: it keeps the CPU from fusing multiplies and adds, see
``jaxshield.rounding``). A study's command run in-process, which would otherwise split
the CPU into one device per core, then leaves the devices as they are, so every test
sees the same devices whatever ran before it.
"""

import atexit
import os
import shutil
import tempfile

import jax
import pytest

import jaxshield  # noqa: F401  (before the backend starts)

_CACHE = tempfile.mkdtemp(prefix="jaxshield-xla-cache-")
atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
jax.devices()


def _subprocess_env(**extra: str) -> dict:
    """A subprocess's environment: CPU only, sharing this session's compilation cache,
    plus ``extra`` variables."""
    cache = {"JAX_COMPILATION_CACHE_DIR": _CACHE,
             "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
             "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}
    return dict(os.environ, JAX_PLATFORMS="cpu", **cache, **extra)


@pytest.fixture
def subprocess_env():
    """``subprocess_env(**extra) -> dict``: the environment for a test's subprocess."""
    return _subprocess_env
