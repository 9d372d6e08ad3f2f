"""Shared test settings.

XLA compiles dominate this suite's time on a 2-core machine, and several tests build
the same programs (each `train.train` call makes a fresh jitted step). JAX's persistent
compilation cache, in one folder per test session, lets a program compiled once be
reused by every later test that builds the same one (in this process, a worker or a
subprocess the test starts). The suite runs on pytest-xdist workers (`-n auto`, one file
per worker): the folder is named in the environment before the workers start, so they
share it.
"""

import os
import tempfile

import jax

_CACHE = os.environ.get("ACOID_TEST_JAX_CACHE") or tempfile.mkdtemp(prefix="acoid-jax-cache-")
os.environ["ACOID_TEST_JAX_CACHE"] = _CACHE  # inherited by the xdist workers
# The scripts and CLIs the tests start as subprocesses (`cli.enable_compile_cache`) use the
# same folder, not ~/.cache/acoid_jax: a warm cache left by earlier runs on a developer's
# machine would hide compile time that a fresh CI machine pays.
os.environ.setdefault("ACOID_JAX_CACHE", _CACHE)
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
