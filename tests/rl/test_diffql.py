"""Diffusion-QL's pure pieces to exact values worked out by hand: max-Q backup, the normalised Q term
and its gradient, chunk discount and reward, TD target, Polyak and EMA-actor updates."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sarm_jax.rl import diffql


def test_max_q_backup_is_max_per_critic_then_min():
    q1 = jnp.array([[1.0, 5.0], [2.0, 3.0]])
    q2 = jnp.array([[4.0, 2.0], [1.0, 6.0]])
    np.testing.assert_array_equal(diffql.max_q_backup(q1, q2), [4.0, 3.0])
    # The other order (min over critics per sample, then max) gives a different backup.
    np.testing.assert_array_equal(jnp.minimum(q1, q2).max(axis=1), [2.0, 3.0])
    with pytest.raises(ValueError, match=r"two \[B, N\] arrays of one shape"):
        diffql.max_q_backup(q1, q2[:, :1])


def test_q_loss_value_and_no_gradient_through_the_normaliser():
    q1, q2 = jnp.array([1.0, 2.0, 3.0]), jnp.array([-2.0, 2.0, 4.0])
    assert float(diffql.q_loss(q1, q2)) == pytest.approx(-0.75, abs=1e-7)
    g1, g2 = jax.grad(diffql.q_loss, argnums=(0, 1))(q1, q2)
    np.testing.assert_array_equal(g2, np.zeros(3))
    # d/dq1 of -mean(q1)/c is -1/(3c) with c = 8/3.
    np.testing.assert_allclose(g1, np.full(3, -1.0 / 8.0), rtol=1e-6)


def test_chunk_discount_and_reward():
    assert float(diffql.chunk_discount(8, 0.995)) == pytest.approx(0.96069, abs=5e-6)
    np.testing.assert_allclose(diffql.chunk_discount(np.array([1, 8]), 0.995), [0.995, 0.995 ** 8], rtol=1e-6)
    r = np.array([[1.0, 2.0, 4.0], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(diffql.chunk_reward(r, 0.5), [1 + 1 + 1, 1.0], rtol=1e-7)
    # Progress deltas telescope with gamma 1.
    phi = np.array([0.0, 0.1, 0.35, 0.3, 0.8, 1.0])
    assert float(diffql.chunk_reward(np.diff(phi), 1.0)) == pytest.approx(phi[-1] - phi[0], abs=1e-6)


def test_td_target_bootstraps_unless_done_and_has_no_gradient():
    y = diffql.td_target(jnp.array([1.0, 1.0]), jnp.array([0.5, 0.5]), jnp.array([1.0, 0.0]), jnp.array([4.0, 4.0]))
    np.testing.assert_array_equal(y, [3.0, 1.0])
    g = jax.grad(lambda v: diffql.td_target(1.0, 0.5, 1.0, v))(2.0)
    assert float(g) == 0.0
    assert float(diffql.critic_loss(jnp.array([1.0, 3.0]), jnp.array([0.0, 2.0]), jnp.array([2.0, 2.0]))) == 3.0


def test_polyak_update_exact():
    target = {"w": jnp.array([1.0, -2.0]), "b": jnp.array(0.0)}
    online = {"w": jnp.array([3.0, 2.0]), "b": jnp.array(10.0)}
    out = diffql.polyak_update(target, online, 0.005)
    np.testing.assert_allclose(out["w"], [1.01, -1.98], rtol=1e-6)
    np.testing.assert_allclose(out["b"], 0.05, rtol=1e-6)


@pytest.mark.parametrize("step,active", [(0, False), (995, False), (999, False), (1000, True), (1003, False),
                                         (1005, True)])
def test_ema_actor_update_schedule_and_value(step, active):
    ema, params = {"w": jnp.array([2.0])}, {"w": jnp.array([4.0])}
    out = diffql.ema_actor_update(ema, params, step, decay=0.995, every=5, start=1000)
    np.testing.assert_allclose(out["w"], [0.995 * 2 + 0.005 * 4 if active else 2.0], rtol=1e-7)
