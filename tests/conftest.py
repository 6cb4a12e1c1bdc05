"""Test-session settings.

The suite compiles many small programs and runs each only a few times, so XLA's CPU backend is told
to spend less effort optimising them (compile time is most of the suite's time; results stay
within every test's tolerance, and bitwise comparisons are always made within one setting).
Subprocesses started by tests inherit the same flags. (Optimisation level 0 is not used: with it,
XLA:CPU produced NaN in a SAC update that is finite at every other level.)

The tests run in two pytest-xdist workers, a test file to each (pyproject's addopts): on a
2-core machine that halves the suite's time. `python -m pytest -n 0` runs them in one process.
Every run lists its 15 slowest tests, to keep the suite within its 15 minutes on such a machine.
"""

import os
import shutil
import tempfile

_FAST_COMPILE = "--xla_backend_optimization_level=1 --xla_llvm_disable_expensive_passes=true"
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_FAST_COMPILE}".strip()

# On an accelerator, each worker takes device memory as it needs it, not most of it at start.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

# The same programs are compiled again in the subprocess runs (a killed and a sharded training
# run) and by in-process runs that build fresh jitted functions: XLA's persistent cache compiles
# each once. One directory per test run, made by the process that starts the run (the workers and
# subprocesses inherit it) and removed when the run ends.
_CACHE_ENV = "JAX_COMPILATION_CACHE_DIR"
_OWN_CACHE = _CACHE_ENV not in os.environ
if _OWN_CACHE:
    os.environ[_CACHE_ENV] = tempfile.mkdtemp(prefix="r3l_jax_tests_xla_")
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"


def pytest_sessionfinish(session):
    if _OWN_CACHE:
        shutil.rmtree(os.environ[_CACHE_ENV], ignore_errors=True)
