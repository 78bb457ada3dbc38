"""Diffusion loss and DDIM sampling, EMA decay and the [-1, 1] normaliser (no neural network)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sarm_jax.policy import diffusion, ema, schedules
from sarm_jax.policy.normalize import MinMaxNormalizer

pytestmark = pytest.mark.compile_bound

SCHED = diffusion.NoiseSchedule.create("squaredcos_cap_v2", 100)


def test_ema_decay_follows_chis_warmup_formula():
    d = ema.ema_decay(jnp.array([0, 1, 10, 10 ** 6]))
    # 1 - (1 + s)^-0.75, capped at 0.9999: 1 - 2^-0.75, 1 - 11^-0.75; 1e6 is above the cap.
    np.testing.assert_allclose(np.asarray(d), [0.0, 0.40539644, 0.83443997, 0.9999], rtol=1e-6)
    assert float(ema.ema_decay(10 ** 6, max_value=1.0)) == pytest.approx(1 - (1 + 1e6) ** -0.75, rel=1e-6)
    assert float(ema.ema_decay(-3)) == 0.0
    # Chi's EMAModel: the first two updates copy, the third uses decay(1).
    np.testing.assert_allclose([float(ema.decay_for_update(k)) for k in range(4)],
                               [0.0, 0.0, 0.40539644, 0.56130866], rtol=1e-6)


def test_ema_update_mixes_leaves():
    out = ema.ema_update({"a": jnp.array([1.0, 2.0])}, {"a": jnp.array([3.0, 6.0])}, 0.25)
    np.testing.assert_allclose(np.asarray(out["a"]), [2.5, 5.0])


def test_schedule_is_the_cosine_cumprod():
    abar = np.cumprod(1 - schedules.betas("squaredcos_cap_v2", 100))
    np.testing.assert_allclose(np.asarray(SCHED.alphas_cumprod), abar, rtol=1e-6)
    assert SCHED.num_train_steps == 100 and SCHED.alphas_cumprod.dtype == jnp.float32


def test_per_item_loss_equals_a_hand_computation():
    rng = np.random.default_rng(0)
    x0 = rng.uniform(-1, 1, (3, 4, 2)).astype(np.float32)
    noise = rng.normal(size=x0.shape).astype(np.float32)
    t = np.array([0, 37, 99], np.int32)

    def toy(x, steps):  # a fixed "denoiser": 0.5 x + 0.01 t
        return 0.5 * x + 0.01 * steps[:, None, None].astype(jnp.float32)

    got = diffusion.per_item_loss(toy, jnp.asarray(x0), SCHED, jnp.asarray(t), jnp.asarray(noise))
    abar = np.cumprod(1 - schedules.betas("squaredcos_cap_v2", 100))[t][:, None, None]
    noisy = np.sqrt(abar) * x0 + np.sqrt(1 - abar) * noise
    want = ((0.5 * noisy + 0.01 * t[:, None, None] - noise) ** 2).mean(axis=(1, 2))
    assert got.shape == (3,)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5)


def test_training_draws_are_uniform_steps_and_standard_noise():
    t, noise = diffusion.draw_training_noise(jax.random.PRNGKey(0), (4000, 2, 3), 100)
    assert t.shape == (4000,) and t.dtype == jnp.int32 and int(t.min()) == 0 and int(t.max()) == 99
    assert abs(float(t.mean()) - 49.5) < 2.0 and abs(float(noise.std()) - 1) < 0.02


def test_ddim_timesteps_leading_spacing_and_step_count_error():
    t, prev = diffusion.ddim_timesteps(100, 10)
    np.testing.assert_array_equal(t, np.arange(90, -1, -10))
    np.testing.assert_array_equal(prev, np.arange(80, -11, -10))
    t3, _ = diffusion.ddim_timesteps(100, 3)
    np.testing.assert_array_equal(t3, [66, 33, 0])
    t100, _ = diffusion.ddim_timesteps(100, 100)
    np.testing.assert_array_equal(t100, np.arange(99, -1, -1))
    with pytest.raises(ValueError, match=r"DDIM inference steps \(101\) exceed the diffusion training steps \(100\)"):
        diffusion.ddim_timesteps(100, 101)
    with pytest.raises(ValueError, match="positive int"):
        diffusion.ddim_timesteps(100, 0)


def _oracle(target):
    """The exact epsilon for data concentrated on ``target``: DDIM must return ``target``."""
    def denoise(x, t):
        a = SCHED.alphas_cumprod[t][:, None, None]
        return (x - jnp.sqrt(a) * target) / jnp.sqrt(1 - a)
    return denoise


@pytest.mark.parametrize("steps", [1, 10, 100])
def test_ddim_with_an_exact_denoiser_recovers_the_target(steps):
    target = jnp.asarray(np.random.default_rng(1).uniform(-0.9, 0.9, (2, 8, 3)), jnp.float32)
    out = diffusion.ddim_sample(_oracle(target), jax.random.PRNGKey(3), target.shape, SCHED, steps)
    np.testing.assert_allclose(np.asarray(out), np.asarray(target), atol=2e-5)
    # A target outside [-1, 1] comes back clipped.
    out = diffusion.ddim_sample(_oracle(3 * target), jax.random.PRNGKey(3), target.shape, SCHED, steps)
    np.testing.assert_allclose(np.asarray(out), np.clip(3 * np.asarray(target), -1, 1), atol=2e-5)


def test_ddim_is_deterministic_given_the_key_and_clipped():
    def wild(x, t):  # a poor denoiser whose x0 estimates leave [-1, 1]
        return -2.0 * x + 0.03 * t[:, None, None]

    sample = jax.jit(lambda k, eta: diffusion.ddim_sample(wild, k, (4, 8, 2), SCHED, 100, eta), static_argnums=1)
    a, b = sample(jax.random.PRNGKey(0), 0.0), sample(jax.random.PRNGKey(0), 0.0)
    c = sample(jax.random.PRNGKey(1), 0.0)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(jnp.abs(a - c).max()) > 1e-3
    assert float(jnp.abs(a).max()) <= 1.0 and float(jnp.abs(a).max()) == 1.0  # clipping was active
    s1 = sample(jax.random.PRNGKey(0), 1.0)
    assert float(jnp.abs(s1).max()) <= 1.0 and float(jnp.abs(s1 - a).max()) > 1e-3


def test_normaliser_round_trip_range_and_constant_dims():
    lo = np.array([-2.0, 0.0, 5.0, 1.0], np.float32)
    hi = np.array([2.0, 10.0, 5.0, 1.00001], np.float32)  # dims 2 and 3 constant (range < 1e-4)
    n = MinMaxNormalizer.from_stats({"obs": (lo, hi), "action": {"min": lo[:2], "max": hi[:2]}})
    x = np.stack([lo, hi, (lo + hi) / 2]).astype(np.float32)
    y = np.asarray(n.normalize("obs", x))
    np.testing.assert_allclose(y[:, :2], [[-1, -1], [1, 1], [0, 0]], atol=1e-6)
    assert np.isfinite(y).all()
    np.testing.assert_allclose(y[0, 2:], 0.0, atol=1e-6)  # a constant dimension maps to 0
    np.testing.assert_allclose(np.asarray(n.unnormalize("obs", y)), x, rtol=1e-6, atol=1e-6)
    z = np.random.default_rng(0).normal(size=(5, 3, 2)).astype(np.float32)
    np.testing.assert_allclose(np.asarray(n.unnormalize("action", n.normalize("action", z))), z, atol=1e-5)
    assert n.dim("obs") == 4 and n.dim("action") == 2


def test_normaliser_rejects_bad_stats():
    good = (np.zeros(2), np.ones(2))
    with pytest.raises(KeyError, match="no 'action' entry"):
        MinMaxNormalizer.from_stats({"obs": good})
    with pytest.raises(ValueError, match=r"stats\['obs'\]: max < min at dimension 1"):
        MinMaxNormalizer.from_stats({"obs": (np.zeros(2), np.array([1.0, -1.0])), "action": good})
    with pytest.raises(ValueError, match=r"stats\['action'\]: min and max must be vectors"):
        MinMaxNormalizer.from_stats({"obs": good, "action": (np.zeros(2), np.ones(3))})
    with pytest.raises(ValueError, match="not finite"):
        MinMaxNormalizer.from_stats({"obs": (np.zeros(2), np.array([1.0, np.nan])), "action": good})
