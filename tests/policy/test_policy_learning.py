"""A tiny diffusion policy learns a bimodal, observation-dependent action distribution."""

import jax
import numpy as np
import pytest
from policy_helpers import tiny_config

from sarm_jax.policy.learner import PolicyLearner

pytestmark = pytest.mark.compile_bound

H = 8


def toy_batch(rng, b):
    """Constant chunks ``a = o + 0.6 s`` with a fair sign s: two modes that move with the
    last observation o ~ U[-0.3, 0.3]; plain regression would average them to o."""
    obs = rng.uniform(-0.3, 0.3, (b, 2, 1)).astype(np.float32)
    sign = rng.choice([-1.0, 1.0], b)
    action = np.broadcast_to((obs[:, -1, 0] + 0.6 * sign)[:, None, None], (b, H, 1))
    return {"obs": obs, "action": np.ascontiguousarray(action, np.float32)}


def test_policy_reproduces_a_bimodal_observation_dependent_distribution():
    config = tiny_config()
    config.train.learning_rate = 3e-3
    stats = {"obs": (np.full(1, -0.3), np.full(1, 0.3)), "action": (np.full(1, -0.9), np.full(1, 0.9))}
    learner = PolicyLearner.create(jax.random.PRNGKey(0), config, 1, 1, stats)
    rng = np.random.default_rng(0)
    first = None
    for _ in range(400):
        learner, info = learner.update(toy_batch(rng, 128))
        first = float(info["loss"]) if first is None else first
    assert float(info["loss"]) < 0.2 * first

    test = toy_batch(np.random.default_rng(1), 256)
    chunks = np.asarray(learner.act(test["obs"], jax.random.PRNGKey(0)))[..., 0]  # EMA, DDIM 10
    o = test["obs"][:, -1, 0][:, None]
    d_up, d_down = np.abs(chunks - (o + 0.6)).mean(1), np.abs(chunks - (o - 0.6)).mean(1)
    err = np.minimum(d_up, d_down)
    # Samples sit on a mode (the modes are 1.2 apart; the mean of both, o, would score 0.6) ...
    assert err.mean() < 0.1 and np.quantile(err, 0.9) < 0.25, (err.mean(), np.quantile(err, 0.9))
    # ... and both modes are drawn about equally often.
    assert 0.35 < (d_up < d_down).mean() < 0.65
