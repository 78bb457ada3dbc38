"""PolicyLearner: denoiser shapes, BC = RA-BC at weight 1, zero gradient at weight 0, RA-BC
statistics and logs, Chi's EMA sequence, DDIM actions, checkpoints and error messages."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from policy_helpers import ACTION_DIM, HORIZON, N_OBS, OBS_DIM, STATS, make_batch, tiny_config

from sarm_jax.checkpoints import Checkpointer
from sarm_jax.policy import ema
from sarm_jax.policy.learner import PolicyLearner
from sarm_jax.policy.transformer import TransformerDenoiser
from sarm_jax.policy.unet import ConditionalUnet1D, Conv1d

pytestmark = pytest.mark.compile_bound

# Known values worked out by hand: deltas, kappa 0.01 -> these weights (mu 0.010875, sigma 0.0224336).
DELTAS = [0.05, 0.02, 0, -0.01, 0.03, 0.005, 0.012, -0.02]
WEIGHTS = np.array([1, 1, 0.378805, 0, 1, 0.434524, 1, 0])


def create(mode="bc", kind="unet", statistics="online", kappa=0.01, **kw):
    return PolicyLearner.create(jax.random.PRNGKey(0), tiny_config(kind, mode, statistics), OBS_DIM, ACTION_DIM,
                                STATS, kappa=kappa, **kw)


@pytest.fixture(scope="module")
def bc():
    return create("bc")


@pytest.fixture(scope="module")
def ra():
    return create("rabc")


@pytest.mark.parametrize("k, stride, padding", [(5, 1, None), (3, 2, (1, 1)), (1, 1, None), (4, 1, (3, 0))])
def test_conv1d_equals_flax_conv_on_the_same_parameters(k, stride, padding):
    x = jax.random.normal(jax.random.PRNGKey(0), (3, 16, 6))
    ref = nn.Conv(10, (k,), strides=(stride,), padding=[padding or (k // 2, k // 2)])
    params = ref.init(jax.random.PRNGKey(1), x)
    ours = Conv1d(10, k, stride=stride, padding=padding)
    assert jax.tree.map(jnp.shape, ours.init(jax.random.PRNGKey(1), x)) == jax.tree.map(jnp.shape, params)
    want = ref.apply(params, x)
    got = ours.apply(params, x)
    assert got.shape == want.shape == (3, (16 + sum(padding or (k // 2, k // 2)) - k) // stride + 1, 10)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=2e-6)


def test_denoisers_map_chunks_to_chunks_and_transformer_is_causal():
    x = jax.random.normal(jax.random.PRNGKey(0), (3, HORIZON, ACTION_DIM))
    t = jnp.array([0, 5, 99])
    obs = jax.random.normal(jax.random.PRNGKey(1), (3, N_OBS, OBS_DIM))
    unet = ConditionalUnet1D(ACTION_DIM, (8, 16, 32), 5, 8, 16)
    p = jax.eval_shape(unet.init, jax.random.PRNGKey(2), x, t, obs)
    assert jax.eval_shape(unet.apply, p, x, t, obs).shape == (3, HORIZON, ACTION_DIM)
    with pytest.raises(ValueError, match=r"horizon 6 must be divisible by 2\^2"):
        jax.eval_shape(unet.init, jax.random.PRNGKey(2), x[:, :6], t, obs)

    for causal in (True, False):
        tf = TransformerDenoiser(ACTION_DIM, n_layer=1, n_head=2, n_emb=16, p_drop_attn=0.0, causal_attn=causal)

        @jax.jit
        def outputs(key):
            q = tf.init(key, x, t, obs)
            return (tf.apply(q, x, t, obs), tf.apply(q, x.at[:, -1].add(1.0), t, obs),
                    tf.apply(q, x, t, obs.at[:, -1].add(1.0)))

        y, late_action, late_obs = outputs(jax.random.PRNGKey(3))
        assert y.shape == (3, HORIZON, ACTION_DIM)
        # Causal: action step 0 sees action step 0 and the time token plus observation step 0.
        leak_a = float(jnp.abs(late_action[:, :-1] - y[:, :-1]).max())
        leak_o = float(jnp.abs(late_obs[:, 0] - y[:, 0]).max())
        # (Outputs are small at initialisation, N(0, 0.02) weights: changes of 1e-6 are real.)
        if causal:
            assert leak_a == 0.0 and leak_o == 0.0
            assert float(jnp.abs(late_obs[:, 1:] - y[:, 1:]).max()) > 1e-7
        else:
            assert leak_a > 1e-7 and leak_o > 1e-7


def test_rabc_with_every_weight_one_is_bc_exactly(bc, ra):
    batch = make_batch(deltas=np.full(8, 0.5))  # all above kappa: weight 1
    lb, ib = bc.update(batch)
    lr, ir = ra.update(batch)
    assert float(ir["weight_mean"]) == 1.0 and float(ir["weight_frac_one"]) == 1.0
    assert float(ib["loss"]) == float(ir["loss"])
    for a, b in zip(jax.tree.leaves(lb.params), jax.tree.leaves(lr.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(ib["loss"]) == pytest.approx(float(ib["bc_loss"]), rel=1e-6)


def test_weight_zero_items_get_zero_gradient(ra):
    batch = {k: jnp.asarray(v) for k, v in make_batch(deltas=DELTAS).items()}
    w, _ = ra.weights(batch)
    np.testing.assert_allclose(np.asarray(w), WEIGHTS, atol=2e-6)

    def objective(actions):
        return ra.loss(ra.params, {**batch, "action": actions}, jax.random.PRNGKey(0), w)[0]

    g = np.abs(np.asarray(jax.jit(jax.grad(objective))(batch["action"]))).reshape(8, -1).max(axis=1)
    assert (g[WEIGHTS == 0] == 0).all() and (g[WEIGHTS > 0] > 0).all(), g


def test_rabc_logs_the_papers_statistics_online_and_global(ra):
    batch = make_batch(deltas=DELTAS)
    l1, info = ra.update(batch)
    assert float(info["rabc_mu"]) == pytest.approx(0.010875, rel=1e-5)
    assert float(info["rabc_sigma"]) == pytest.approx(0.0224336, rel=1e-5)
    assert float(info["weight_mean"]) == pytest.approx(WEIGHTS.mean(), abs=1e-6)
    assert float(info["weight_frac_zero"]) == 0.25 and float(info["weight_frac_one"]) == 0.5
    assert float(info["effective_batch_size"]) == pytest.approx(WEIGHTS.sum() ** 2 / (WEIGHTS ** 2).sum(), rel=1e-5)
    # The objective is Eq. 5 over the per-item losses of the step's draws; bc_loss their mean.
    losses = np.asarray(jax.jit(ra.per_item_loss)(ra.params, batch, jax.random.fold_in(ra.rng, 0)))
    assert float(info["loss"]) == pytest.approx((WEIGHTS * losses).sum() / (WEIGHTS.sum() + 1e-6), rel=1e-5)
    assert float(info["bc_loss"]) == pytest.approx(losses.mean(), rel=1e-5)
    l2, info2 = l1.update(make_batch(seed=1, deltas=np.array(DELTAS) + 0.1))
    assert float(info2["rabc_count"]) == 16
    assert float(info2["rabc_mu"]) == pytest.approx(0.060875, rel=1e-5)

    g = create("rabc", statistics="global", global_deltas=np.array(DELTAS) * 2)
    g1, ginfo = g.update(batch)
    assert float(ginfo["rabc_mu"]) == pytest.approx(0.02175, rel=1e-5)
    assert float(ginfo["rabc_count"]) == 8 and float(g1.welford.n) == 8  # fixed, not updated
    np.testing.assert_allclose(float(ginfo["rabc_sigma"]), 2 * 0.0224336, rtol=1e-5)


def test_ema_follows_chis_update_sequence(bc):
    batches = [make_batch(seed=s) for s in range(3)]
    l1, i1 = bc.update(batches[0])
    l2, i2 = l1.update(batches[1])
    l3, i3 = l2.update(batches[2])
    assert [float(i["ema_decay"]) for i in (i1, i2, i3)] == pytest.approx([0.0, 0.0, 0.40539644], rel=1e-6)
    for a, b in zip(jax.tree.leaves(l2.ema_params), jax.tree.leaves(l2.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    want = ema.ema_update(l2.ema_params, l3.params, ema.ema_decay(1))
    diffs = [float(jnp.abs(a - b).max()) for a, b in zip(jax.tree.leaves(l3.ema_params), jax.tree.leaves(want))]
    assert max(diffs) < 1e-6  # float32 rounding of the mix; a step moves parameters by ~1e-3
    assert max(float(jnp.abs(a - b).max()) for a, b in zip(jax.tree.leaves(l3.ema_params),
                                                             jax.tree.leaves(l3.params))) > 1e-6
    assert int(l3.step) == 3


def test_act_samples_raw_chunks_within_the_data_range(bc):
    learner, _ = bc.update(make_batch())
    obs = make_batch(b=4, seed=5)["obs"]
    a = learner.act(obs, jax.random.PRNGKey(0), num_inference_steps=100)
    assert a.shape == (4, HORIZON, ACTION_DIM) and a.dtype == jnp.float32
    lo, hi = STATS["action"]
    assert (np.asarray(a) >= lo - 1e-5).all() and (np.asarray(a) <= hi + 1e-5).all()
    np.testing.assert_array_equal(np.asarray(a), np.asarray(learner.act(obs, jax.random.PRNGKey(0),
                                                                         num_inference_steps=100)))
    assert float(jnp.abs(a - learner.act(obs, jax.random.PRNGKey(1), num_inference_steps=100)).max()) > 1e-3
    with pytest.raises(ValueError, match=r"DDIM inference steps \(101\) exceed the diffusion training steps \(100\)"):
        learner.act(obs, jax.random.PRNGKey(0), num_inference_steps=101)
    with pytest.raises(ValueError, match=r"'obs' has shape \(4, 3, 5\), expected \('B', 2, 5\)"):
        learner.act(np.zeros((4, 3, OBS_DIM), np.float32), jax.random.PRNGKey(0))


def test_checkpoint_restores_normaliser_ema_and_statistics(ra, tmp_path):
    learner, _ = ra.update(make_batch(deltas=DELTAS))
    ckpt = Checkpointer(tmp_path / "ckpt")
    ckpt.save(1, learner)
    fresh = PolicyLearner.create(jax.random.PRNGKey(9), tiny_config("unet", "rabc"), OBS_DIM, ACTION_DIM,
                                 {"obs": (np.zeros(OBS_DIM), np.ones(OBS_DIM)), "action": STATS["action"]},
                                 kappa=0.5)
    back = ckpt.restore(fresh)
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(learner)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(back.normalizer.mins["obs"]), -np.ones(OBS_DIM))
    assert float(back.welford.n) == 8 and float(back.kappa) == pytest.approx(0.01)


def test_bad_batches_and_configs_raise_clear_errors(bc, ra):
    batch = make_batch()
    with pytest.raises(ValueError, match=r"'action' has shape \(8, 6, 2\), expected \('B', 8, 2\)"):
        bc.update({**batch, "action": batch["action"][:, :6]})
    with pytest.raises(ValueError, match="RA-BC batch has no 'progress_delta' field"):
        ra.update({k: v for k, v in batch.items() if k != "progress_delta"})
    with pytest.raises(ValueError, match="positive float kappa"):
        create("rabc", kappa="auto")
    with pytest.raises(ValueError, match="needs global_deltas"):
        create("rabc", statistics="global")
    with pytest.raises(ValueError, match=r"stats\['obs'\] have 5 dimensions, expected 4"):
        PolicyLearner.create(jax.random.PRNGKey(0), tiny_config(), 4, ACTION_DIM, STATS)
    with pytest.raises(ValueError, match="policy mode must be one of"):
        create("awr")
