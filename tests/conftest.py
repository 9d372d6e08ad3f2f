"""Shared test settings.

XLA compiles dominate this suite's time on a 2-core machine, and several tests build
the same programs (each `train.train` call makes a fresh jitted step). JAX's persistent
compilation cache, in one folder per test session, lets a program compiled once be
reused by every later test that builds the same one (in this process, a worker or a
subprocess the test starts). The suite runs on pytest-xdist workers (`-n auto`, one file
per worker): the folder is named in the environment before the workers start, so they
share it.

The suite compiles hundreds of programs and runs each on a few tiny arrays, so XLA's
LLVM optimisation costs far more here than it saves: the backend compiles at
optimisation level 0 (`TEST_XLA_FLAGS`, set before any backend starts, so workers and
subprocesses compile the same way; a test that sets its own XLA_FLAGS for a
subprocess starts from $ACOID_TEST_XLA_FLAGS). The code runs about 2x slower, which
tiny arrays do not notice, and some sums are taken in another order, which moves
results by float rounding only (XLA's CPU backend does no fast-math at any level;
docs/testing.md has the two tolerances this touched). The benchmarks, the training
command and the experiments keep XLA's defaults.
"""

import os
import tempfile

TEST_XLA_FLAGS = "--xla_backend_optimization_level=0"
os.environ["ACOID_TEST_XLA_FLAGS"] = TEST_XLA_FLAGS
if TEST_XLA_FLAGS not in os.environ.get("XLA_FLAGS", ""):  # xdist workers inherit it
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAGS}".strip()

import jax  # noqa: E402  (after XLA_FLAGS: the backend reads it once, when it starts)

_CACHE = os.environ.get("ACOID_TEST_JAX_CACHE") or tempfile.mkdtemp(prefix="acoid-jax-cache-")
os.environ["ACOID_TEST_JAX_CACHE"] = _CACHE  # inherited by the xdist workers
# The scripts and CLIs the tests start as subprocesses (`cli.enable_compile_cache`) use the
# same folder, not ~/.cache/acoid_jax: a warm cache left by earlier runs on a developer's
# machine would hide compile time that a fresh CI machine pays.
os.environ.setdefault("ACOID_JAX_CACHE", _CACHE)
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
