import os
import shutil
import sys
import tempfile
import uuid
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# launch.py and configs import from the repo root; tests import helper modules from here.
for p in (str(REPO), str(Path(__file__).parent)):
    if p not in sys.path:
        sys.path.insert(0, p)
os.environ.setdefault("MUJOCO_GL", "egl")

# One XLA compilation cache per test run, shared by the xdist workers and the subprocesses they
# start (through the environment): many tests compile the same env step, train step or sampler,
# and on 2 CPU cores compiling is most of their time.  The cache starts empty every run.
_RUN = os.environ.get("PYTEST_XDIST_TESTRUNUID") or os.environ.setdefault("SARM_TEST_RUN", uuid.uuid4().hex)
JIT_CACHE = Path(tempfile.gettempdir()) / f"sarm_jax_test_jit_cache_{_RUN}"
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(JIT_CACHE))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
if "jax" in sys.modules:  # imported before this file (a plugin): the environment came too late for it
    sys.modules["jax"].config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    sys.modules["jax"].config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def pytest_sessionfinish(session):
    if not hasattr(session.config, "workerinput"):  # the controller (or a run without xdist)
        shutil.rmtree(JIT_CACHE, ignore_errors=True)


# A `compile_bound` file compiles many small programs and runs each briefly: there XLA's CPU
# backend spends more time optimising code than running it, so the file is compiled unoptimised
# (`jax_disable_most_optimizations`).  Files whose time goes into running MJX physics, or whose
# packed-equals-alone checks are tight, stay optimised; which way each file is faster was
# measured side by side (experiments/benchmarks/RESULTS.md, "Test suite time").  The
# environment carries the choice to the launch.py runs a test starts.  The flag is not part of
# jit's in-memory cache key (it is of the persistent cache's), so a change of it clears the
# in-memory caches: an MJX step compiled unoptimised is never reused by an optimised test.
@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    import jax

    fast = item.get_closest_marker("compile_bound") is not None
    os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] = "1" if fast else "0"
    if jax.config._read("jax_disable_most_optimizations") != fast:
        jax.clear_caches()
        jax.config.update("jax_disable_most_optimizations", fast)
