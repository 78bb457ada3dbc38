"""DiffQLLearner (eta = 0 as exactly a BC update is pinned in test_raql_job.py): the EMA actor and target critics
follow their exact formulas, gradients flow through the (rematerialised) sampler, the max-Q
backup with one sample is the plain backup, the critic loss falls on a fixed dataset, errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from rl_helpers import ACTION_DIM, HORIZON, N_OBS, OBS_DIM, STATS, memory_dataset, tiny_policy_config, tiny_rl_config

from sarm_jax.policy.learner import PolicyLearner
from sarm_jax.rl.learner import DiffQLLearner, train_step, with_optimizer
from sarm_jax.rl.transitions import chunk_transitions

pytestmark = pytest.mark.compile_bound


def leaves_equal(a, b):
    return all(bool(jnp.array_equal(x, y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


@pytest.fixture(scope="module")
def actor():
    c = tiny_policy_config()
    c.train.grad_clip_norm = 1.0
    a = PolicyLearner.create(jax.random.PRNGKey(0), c, OBS_DIM, ACTION_DIM, STATS)
    return with_optimizer(a, c.train)


@pytest.fixture(scope="module")
def transitions():
    phi = np.concatenate([np.linspace(0, 1, 12), np.linspace(0, 0.5, 10)]).astype(np.float32)
    return chunk_transitions(memory_dataset([12, 10], [True, False], phi), gamma=0.995)


# Multi-step tests share one learner configuration and one jitted step compiled unoptimised
# (XLA's CPU backend otherwise spends most of such a test compiling).
MAIN = dict(eta=0.1, ema_start=1, ema_every=1)
fast_step = jax.jit(train_step, compiler_options={"xla_backend_optimization_level": 0})


def batch(transitions, seed=0, b=8):
    return transitions.sample(seed, b)


def test_ema_actor_and_polyak_targets_exact(actor, transitions):
    ql0 = DiffQLLearner.create(jax.random.PRNGKey(1), tiny_rl_config(**MAIN), actor)
    ql1, _ = fast_step(ql0, batch(transitions, 0, b=16))
    # Update 0 is before ema_start: the EMA actor is still the starting EMA weights.
    assert leaves_equal(ql1.actor.ema_params, actor.ema_params)
    assert not leaves_equal(ql1.actor.params, actor.params)
    ql2, _ = fast_step(ql1, batch(transitions, 1, b=16))
    for e, e_prev, p in zip(*(jax.tree.leaves(t) for t in (ql2.actor.ema_params, ql1.actor.ema_params,
                                                            ql2.actor.params))):
        np.testing.assert_allclose(e, 0.995 * e_prev + 0.005 * p, rtol=1e-6, atol=1e-7)
    for t, t_prev, p in zip(*(jax.tree.leaves(x) for x in (ql1.target_critic_params, ql0.target_critic_params,
                                                           ql1.critic_params))):
        np.testing.assert_allclose(t, 0.995 * t_prev + 0.005 * p, rtol=1e-6, atol=1e-7)
    assert not leaves_equal(ql1.critic_params, ql0.critic_params)
    assert int(ql2.step) == 2


def test_q_term_gradient_flows_through_the_sampler_and_remat_is_exact(actor):
    ql = DiffQLLearner.create(jax.random.PRNGKey(1), tiny_rl_config(), actor)
    obs_n = jax.random.uniform(jax.random.PRNGKey(2), (4, N_OBS, OBS_DIM), minval=-1, maxval=1)

    def q_term(params, remat):
        x = ql.sample_normalized(params, obs_n, jax.random.PRNGKey(3), remat)[:, ql.executed]
        return ql.critic.apply({"params": ql.critic_params}, obs_n, x)[0].mean()

    grad = jax.jit(jax.grad(q_term), static_argnums=1, compiler_options={"xla_backend_optimization_level": 0})
    g, g_plain = grad(actor.params, True), grad(actor.params, False)
    norm = float(jnp.sqrt(sum(jnp.sum(x ** 2) for x in jax.tree.leaves(g))))
    assert norm > 1e-6
    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g_plain)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)


def test_max_q_backup_with_one_sample_is_the_plain_backup(actor):
    plain = DiffQLLearner.create(jax.random.PRNGKey(1), tiny_rl_config(), actor)
    maxq = DiffQLLearner.create(jax.random.PRNGKey(1), tiny_rl_config(max_q_backup=True, n_backup_samples=1), actor)
    ten = DiffQLLearner.create(jax.random.PRNGKey(1), tiny_rl_config(max_q_backup=True), actor)
    nxt = jax.random.uniform(jax.random.PRNGKey(2), (3, N_OBS, OBS_DIM), minval=-1, maxval=1)
    k = jax.random.PRNGKey(4)
    np.testing.assert_array_equal(plain.next_value(nxt, k), maxq.next_value(nxt, k))
    assert ten.next_value(nxt, k).shape == (3,)


def test_critic_loss_falls_over_200_updates(actor, transitions):
    ql = DiffQLLearner.create(jax.random.PRNGKey(1), tiny_rl_config(**MAIN), actor)
    losses = []
    for step in range(200):
        ql, info = fast_step(ql, batch(transitions, step % 4, b=16))
        losses.append(float(info["critic_loss"]))
    assert np.isfinite(losses).all()
    assert np.mean(losses[-20:]) < 0.5 * np.mean(losses[:20])


def test_act_shapes_and_selection(actor):
    ql = DiffQLLearner.create(jax.random.PRNGKey(1), tiny_rl_config(), actor)
    obs = np.zeros((2, N_OBS, OBS_DIM), np.float32)
    for sel in ("ema", "argmax"):
        out = ql.act(obs, jax.random.PRNGKey(0), selection=sel, n_candidates=3)
        assert out.shape == (2, HORIZON, ACTION_DIM)
        assert bool(jnp.all(jnp.abs(out) <= 1.0 + 1e-5))
    # The RA-QL sampler and the actor's own act (the MJX evaluation) take the same DDIM steps.
    assert ql.actor.num_inference_steps == 2
    np.testing.assert_allclose(ql.act(obs, jax.random.PRNGKey(5)), ql.actor.act(obs, jax.random.PRNGKey(5)),
                               atol=1e-6)
    with pytest.raises(ValueError, match="action selection must be one of"):
        ql.act(obs, jax.random.PRNGKey(0), selection="best")


def test_errors(actor, transitions):
    with pytest.raises(ValueError, match="rl.eta must be >= 0"):
        DiffQLLearner.create(jax.random.PRNGKey(1), tiny_rl_config(eta=-1.0), actor)
    with pytest.raises(ValueError, match=r"rl.tau must lie in \(0, 1\]"):
        DiffQLLearner.create(jax.random.PRNGKey(1), tiny_rl_config(tau=0.0), actor)
    ql = DiffQLLearner.create(jax.random.PRNGKey(1), tiny_rl_config(), actor)
    b = batch(transitions)
    with pytest.raises(ValueError, match=r"lacks \['not_done'\]"):
        ql.update({k: v for k, v in b.items() if k != "not_done"})
    with pytest.raises(ValueError, match="'next_obs' has shape"):
        ql.update({**b, "next_obs": b["next_obs"][:, :1]})
    with pytest.raises(ValueError, match="'reward' has shape"):
        ql.update({**b, "reward": b["reward"][:3]})
