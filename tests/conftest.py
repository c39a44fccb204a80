"""Shared test setup: one on-disk XLA compilation cache for the whole session.

Many tests build configs that differ only in fields the compiled program does not see
(e.g. ``shield`` for ``init``), so identical programs recur under new Python closures;
the persistent cache compiles each distinct program once per session. It lives in a
temporary folder removed at exit and changes no result.
"""

import atexit
import shutil
import tempfile

import jax

_CACHE = tempfile.mkdtemp(prefix="jaxshield-xla-cache-")
atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
