"""tests/conftest.py compiles a `compile_bound` test unoptimised, in-process and in the runs it starts."""

import os
import subprocess
import sys

import jax
import pytest

_CHILD = "import jax; print(jax.config._read('jax_disable_most_optimizations'))"


@pytest.mark.compile_bound
def test_a_compile_bound_test_and_its_subprocesses_compile_unoptimised():
    assert jax.config._read("jax_disable_most_optimizations") is True
    assert os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] == "1"
    out = subprocess.run([sys.executable, "-c", _CHILD], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "True"


def test_other_tests_compile_optimised():
    assert jax.config._read("jax_disable_most_optimizations") is False
    out = subprocess.run([sys.executable, "-c", _CHILD], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
