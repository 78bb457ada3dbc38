"""Diffusion noise schedules against the reference definitions (diffusers, Diffusion-QL)."""

import jax.numpy as jnp
import numpy as np
import pytest

from sarm_jax.policy import schedules


def test_cosine_known_values():
    b = schedules.betas("squaredcos_cap_v2", 100)
    assert b.shape == (100,) and b.dtype == np.float64
    np.testing.assert_allclose(b[[0, 1, 49, 98, 99]],
                               [6.31281598e-4, 1.11693704e-3, 3.05931243e-2, 0.749939, 0.999], rtol=1e-6)
    assert b.max() == 0.999 and (np.diff(b) > 0).all()


def test_linear_is_diffusers_default():
    b = schedules.betas("linear", 1000)
    assert b[0] == 1e-4 and b[-1] == 0.02
    np.testing.assert_allclose(np.diff(b), (0.02 - 1e-4) / 999, rtol=1e-9)


def test_vp_is_diffusion_ql():
    n = 5
    b = schedules.betas("vp", n)
    t = np.arange(1, n + 1)
    np.testing.assert_allclose(b, 1 - np.exp(-0.1 / n - 0.5 * 9.9 * (2 * t - 1) / n ** 2), rtol=1e-14)
    # alpha_bar_N = exp(-integral_0^1 (0.1 + 9.9 s) ds) = exp(-5.05), for any N.
    for steps in (5, 100):
        np.testing.assert_allclose(schedules.alphas_cumprod(schedules.betas("vp", steps))[-1],
                                   np.exp(-5.05), rtol=1e-12)
    np.testing.assert_allclose(b[0], 1 - np.exp(-0.02 - 0.198), rtol=1e-12)


def test_alphas_cumprod():
    b = np.array([0.1, 0.2, 0.5])
    np.testing.assert_allclose(schedules.alphas_cumprod(b), [0.9, 0.72, 0.36], rtol=1e-12)
    out = schedules.alphas_cumprod(jnp.asarray(b))
    assert not isinstance(out, np.ndarray)
    np.testing.assert_allclose(out, [0.9, 0.72, 0.36], rtol=1e-6)


def test_bad_arguments():
    with pytest.raises(ValueError, match="squaredcos_cap_v2, linear, vp") as e:
        schedules.betas("cosine", 10)
    assert "'cosine'" in str(e.value)
    for bad in (0, -3, 2.0):
        with pytest.raises(ValueError, match="num_steps"):
            schedules.betas("linear", bad)
