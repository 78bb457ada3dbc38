"""RA-BC (paper Eq. 3-7): deltas, Welford statistics, weights and the weighted loss, pinned to
independently computed values, on numpy and jax, on one and two devices."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sarm_jax.policy import rabc

DELTAS = np.array([.05, .02, 0, -.01, .03, .005, .012, -.02])
KAPPA = 0.01
MU = 0.010875
M2 = 0.003522875  # sum of squared deviations, exact in decimal
SIGMA = (M2 / 7) ** 0.5  # sample std, 0.0224336 to the 6 digits quoted
W = np.array([1, 1, 0.378805, 0, 1, 0.434524, 1, 0])
LOSS = 3.894094


def _assert_state(s, n, mean, m2, rtol=1e-12):
    assert float(s.n) == n
    np.testing.assert_allclose(float(s.mean), mean, rtol=rtol)
    np.testing.assert_allclose(float(s.m2), m2, rtol=rtol)


# ------------------------------------------------------------------------ Eq. 4: deltas

def test_progress_deltas_known_values():
    p = np.array([0, .1, .2, .3, .35, .5])
    want = [.2, .2, .15, .2, .15, 0]
    np.testing.assert_allclose(rabc.progress_deltas(p, 2), want, rtol=1e-12, atol=1e-15)
    out = jax.jit(rabc.progress_deltas, static_argnums=1)(jnp.asarray(p), 2)
    assert isinstance(out, jax.Array)
    np.testing.assert_allclose(out, want, rtol=1e-6, atol=1e-7)
    # 2-D batch of equal-length episodes: row by row the same.
    batch = np.stack([p, p[::-1]])
    out2 = rabc.progress_deltas(batch, 2)
    np.testing.assert_allclose(out2[0], want, atol=1e-15)
    np.testing.assert_allclose(out2[1], rabc.progress_deltas(p[::-1], 2), atol=1e-15)


def test_progress_deltas_ragged_stays_in_episode():
    p = np.array([0, .1, .2, .3, .35, .5, 0, .4, .9])
    off = np.array([0, 6, 9])
    want = np.concatenate([rabc.progress_deltas(p[:6], 2), rabc.progress_deltas(p[6:], 2)])
    np.testing.assert_allclose(rabc.progress_deltas_ragged(p, off, 2), want, atol=1e-15)
    np.testing.assert_allclose(want[6:], [.9, .5, 0], atol=1e-15)
    out = jax.jit(rabc.progress_deltas_ragged, static_argnums=2)(jnp.asarray(p), jnp.asarray(off), 2)
    np.testing.assert_allclose(out, want, atol=1e-7)
    with pytest.raises(ValueError, match="offsets"):
        rabc.progress_deltas_ragged(p, np.array([0, 6, 8]), 2)


def test_nan_progress_names_the_frame():
    p = np.array([0, .1, np.nan, .3])
    with pytest.raises(ValueError, match="frame 2"):
        rabc.progress_deltas(p, 1)
    with pytest.raises(ValueError, match="frame 2"):
        rabc.progress_deltas(jnp.asarray(p), 1)
    with pytest.raises(ValueError, match="episode 1, frame 3"):
        rabc.progress_deltas(np.array([[0, .1, .2, .3], [0, .1, .2, np.nan]]), 1)
    ragged = np.array([0, .5, 1, 0, np.nan, 1])
    with pytest.raises(ValueError, match=r"frame 4 \(episode 1, frame 1 of it\)"):
        rabc.progress_deltas_ragged(ragged, np.array([0, 3, 6]), 1)


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "2"])
def test_delta_must_be_positive_int(bad):
    with pytest.raises(ValueError, match="positive int"):
        rabc.progress_deltas(np.zeros(4), bad)


# ------------------------------------------------------------------------ Welford statistics

def test_welford_known_values_and_merge():
    one = rabc.welford_update(rabc.welford_init(), DELTAS)
    _assert_state(one, 8, MU, M2, rtol=1e-6)
    np.testing.assert_allclose(rabc.welford_std(one), SIGMA, rtol=1e-12)
    assert round(float(rabc.welford_std(one)), 7) == 0.0224336
    np.testing.assert_allclose(rabc.welford_mean(one), MU, rtol=1e-12)
    # 3 + 5 merged equals one pass over the 8 (float64: to rounding).
    a = rabc.welford_update(rabc.welford_init(), DELTAS[:3])
    b = rabc.welford_update(rabc.welford_init(), DELTAS[3:])
    _assert_state(rabc.welford_merge(a, b), 8, float(one.mean), float(one.m2))
    # Sequential updates: the same.
    _assert_state(rabc.welford_update(a, DELTAS[3:]), 8, float(one.mean), float(one.m2))
    # global_stats is the one-shot version of the same numbers.
    _assert_state(rabc.global_stats(DELTAS), 8, float(one.mean), float(one.m2))


def test_welford_mask():
    # Masked-out items (even NaN) are ignored: 3 + 5 with junk padding equals the 8.
    pad_a = np.concatenate([DELTAS[:3], [np.nan, 7.0]])
    pad_b = np.concatenate([DELTAS[3:], [-3.0]])
    a = rabc.welford_update(rabc.welford_init(), pad_a, np.arange(5) < 3)
    b = rabc.welford_update(rabc.welford_init(), pad_b, np.arange(6) < 5)
    _assert_state(rabc.welford_merge(a, b), 8, MU, M2, rtol=1e-6)
    full = rabc.welford_update(rabc.welford_init(), DELTAS)
    _assert_state(rabc.welford_merge(a, b), 8, float(full.mean), float(full.m2))
    # The same on jax, under jit.
    upd = jax.jit(rabc.welford_update)
    aj = upd(rabc.welford_init(), jnp.asarray(pad_a), jnp.arange(5) < 3)
    bj = upd(rabc.welford_init(), jnp.asarray(pad_b), jnp.arange(6) < 5)
    mj = jax.jit(rabc.welford_merge)(aj, bj)
    assert isinstance(mj.mean, jax.Array)
    _assert_state(mj, 8, MU, M2, rtol=2e-6)
    # An empty mask changes nothing; a shape mismatch is an error.
    _assert_state(rabc.welford_update(full, DELTAS, np.zeros(8, bool)), 8, float(full.mean), float(full.m2))
    with pytest.raises(ValueError, match="mask shape"):
        rabc.welford_update(full, DELTAS, np.ones(7, bool))
    with pytest.raises(ValueError, match="NaN"):
        rabc.welford_update(full, pad_a)


def test_welford_few_items():
    s0 = rabc.welford_init()
    assert float(rabc.welford_std(s0)) == 0 and float(s0.n) == 0
    s1 = rabc.welford_update(s0, np.array([-0.3]))
    assert float(rabc.welford_std(s1)) == 0
    assert float(rabc.welford_mean(s1)) == 0  # mean -0.3 clamped at 0
    assert float(s1.mean) == -0.3
    _assert_state(rabc.welford_merge(s0, s1), 1, -0.3, 0)
    _assert_state(rabc.welford_merge(s1, s0), 1, -0.3, 0)


def test_welford_count_1e7_no_overflow():
    # numpy (float64): one batch of 10^7, and two states of 5*10^6 whose merge multiplies the
    # counts (2.5e13, far beyond int32).
    n = 10 ** 7
    s = rabc.welford_update(rabc.welford_init(), np.ones(n))
    _assert_state(s, n, 1.0, 0.0)
    a = rabc.WelfordState(np.float64(n // 2), np.float64(0.0), np.float64(0.0))
    b = rabc.WelfordState(np.float64(n // 2), np.float64(1.0), np.float64(0.0))
    _assert_state(rabc.welford_merge(a, b), n, 0.5, n / 4)  # variance of n/2 zeros + n/2 ones
    # jax (float32 unless x64): 10^4 jitted updates of 1000 items each reach exactly 10^7.
    base = jnp.linspace(-1.0, 1.0, 1000)

    @jax.jit
    def run(state):
        return jax.lax.fori_loop(0, 10 ** 4, lambda i, st: rabc.welford_update(st, base * 0.01 + 0.02), state)

    sj = run(rabc.welford_init())
    assert float(sj.n) == n
    ref = np.linspace(-1.0, 1.0, 1000) * 0.01 + 0.02
    np.testing.assert_allclose(float(sj.mean), ref.mean(), rtol=1e-4)
    np.testing.assert_allclose(float(rabc.welford_std(sj)), ref.std(), rtol=1e-4)
    # Merging two jax states of 5*10^6: no overflow in n_a * n_b.
    aj = jax.tree.map(jnp.asarray, a)
    bj = jax.tree.map(jnp.asarray, b)
    _assert_state(jax.jit(rabc.welford_merge)(aj, bj), n, 0.5, n / 4, rtol=1e-6)


TWO_DEVICES = textwrap.dedent('''
    import sys
    import jax, jax.numpy as jnp, numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
    assert jax.device_count() == 2, jax.devices()
    from sarm_jax.policy import rabc
    deltas = np.array({deltas!r})
    shard_map = getattr(jax, "shard_map", None)
    if shard_map is None:
        from jax.experimental.shard_map import shard_map

    def stats(devices):
        mesh = Mesh(np.array(devices), ("data",))
        x = jax.device_put(jnp.asarray(deltas), NamedSharding(mesh, P("data")))
        # (a) jit over the globally sharded batch.
        g = jax.jit(rabc.welford_update)(rabc.welford_init(), x)
        # (b) one state per shard (shard_map), then merged with Chan's formula.
        def local(v):
            s = rabc.welford_update(rabc.welford_init(), v)
            return jax.tree.map(lambda a: a[None], s)
        per = shard_map(local, mesh=mesh, in_specs=P("data"), out_specs=P("data"))(x)
        parts = [jax.tree.map(lambda a: a[i], per) for i in range(len(devices))]
        m = parts[0]
        for p in parts[1:]:
            m = rabc.welford_merge(m, p)
        return [np.array([float(s.n), float(s.mean), float(s.m2)]) for s in (g, m)], len(parts)

    (g1, m1), k1 = stats(jax.devices()[:1])
    (g2, m2), k2 = stats(jax.devices())
    assert (k1, k2) == (1, 2)
    print("stats", g1, m1, g2, m2)
    want = np.array([8, {mu!r}, {m2!r}])
    for s in (g1, m1, g2, m2):
        assert s[0] == 8
        np.testing.assert_allclose(s, g1, rtol=1e-6)
        np.testing.assert_allclose(s, want, rtol=1e-6)
    print("two_devices_ok")
''')


def test_two_devices_equal_one():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    repo = Path(__file__).resolve().parents[2]
    script = TWO_DEVICES.format(deltas=DELTAS.tolist(), mu=MU, m2=M2)
    r = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True,
                       timeout=300, cwd=repo)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "two_devices_ok" in r.stdout


# ------------------------------------------------------------------------ Eq. 5-7

def test_weights_and_loss_known_values():
    s = rabc.global_stats(DELTAS)
    mu, sigma = rabc.welford_mean(s), rabc.welford_std(s)
    w = rabc.rabc_weights(DELTAS, mu, sigma, KAPPA)
    np.testing.assert_allclose(w, W, rtol=1e-6)
    assert set(w[[0, 1, 4, 6]]) == {1.0} and set(w[[3, 7]]) == {0.0}
    losses = np.arange(1.0, 9.0)
    np.testing.assert_allclose(rabc.weighted_loss(losses, w), LOSS, rtol=1e-6)
    # jax, jitted, float32: the same to float32 precision.
    wj = jax.jit(rabc.rabc_weights)(jnp.asarray(DELTAS), jnp.float32(MU), jnp.float32(SIGMA), KAPPA)
    assert isinstance(wj, jax.Array)
    np.testing.assert_allclose(wj, W, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(jax.jit(rabc.weighted_loss)(jnp.asarray(losses), wj), LOSS, rtol=1e-5)


def test_mean_is_clamped_inside():
    r = np.array([-0.02, 0.0, 0.004, 0.008])
    np.testing.assert_allclose(rabc.rabc_weights(r, -0.5, 0.01, KAPPA), rabc.rabc_weights(r, 0.0, 0.01, KAPPA))


def test_all_progressing_is_plain_bc():
    r = np.linspace(0.011, 0.5, 16)
    w = rabc.rabc_weights(r, 0.02, 0.1, KAPPA)
    assert (w == 1).all()
    losses = np.random.default_rng(0).uniform(0, 3, 16)
    np.testing.assert_allclose(rabc.weighted_loss(losses, w), losses.mean(), rtol=1e-6)
    wj = rabc.rabc_weights(jnp.asarray(r), 0.02, 0.1, KAPPA)
    assert bool((wj == 1).all())
    np.testing.assert_allclose(rabc.weighted_loss(jnp.asarray(losses), wj), losses.mean(), rtol=1e-6)


def test_zero_weight_gets_zero_gradient():
    w = jnp.asarray(W, jnp.float32)
    g = jax.grad(rabc.weighted_loss)(jnp.arange(1.0, 9.0), w)
    np.testing.assert_array_equal(np.asarray(g)[W == 0], 0)
    assert (np.asarray(g)[W > 0] > 0).all()
    np.testing.assert_allclose(g, W / (W.sum() + 1e-6), rtol=1e-6)
    # Weights are constants of the objective.
    gw = jax.grad(rabc.weighted_loss, argnums=1)(jnp.arange(1.0, 9.0), w)
    np.testing.assert_array_equal(gw, 0)


def test_weights_reject_bad_inputs():
    with pytest.raises(ValueError, match="kappa"):
        rabc.rabc_weights(DELTAS, MU, SIGMA, 0.0)
    with pytest.raises(ValueError, match="NaN"):
        rabc.rabc_weights(np.array([0.1, np.nan]), MU, SIGMA, KAPPA)
    with pytest.raises(ValueError, match="shape"):
        rabc.weighted_loss(np.ones(3), np.ones(4))


def test_auto_kappa():
    # The paper: delta 25 at 30 fps and kappa 0.01 <-> a top-5% episode of 2500 frames.
    lengths = np.linspace(2000, 6000, 101)  # 5th percentile: 2200
    np.testing.assert_allclose(rabc.auto_kappa(25, lengths), 25 / 2200, rtol=1e-12)
    np.testing.assert_allclose(rabc.auto_kappa(25, np.full(20, 2500)), 0.01, rtol=1e-12)
    np.testing.assert_allclose(rabc.auto_kappa(8, lengths, percentile=50), 8 / 4000, rtol=1e-12)
    np.testing.assert_allclose(rabc.auto_kappa(25, jnp.asarray(lengths)), 25 / 2200, rtol=1e-6)
    for bad in ([], [100, 0]):
        with pytest.raises(ValueError):
            rabc.auto_kappa(25, np.array(bad))


def test_weight_stats():
    st = rabc.weight_stats(W)
    np.testing.assert_allclose(st["weight_mean"], W.mean(), rtol=1e-12)
    assert float(st["weight_frac_zero"]) == 0.25 and float(st["weight_frac_one"]) == 0.5
    np.testing.assert_allclose(st["effective_batch_size"], W.sum() ** 2 / (W ** 2).sum(), rtol=1e-12)
    assert float(rabc.weight_stats(np.ones(32))["effective_batch_size"]) == 32
    assert float(rabc.weight_stats(np.zeros(4))["effective_batch_size"]) == 0
    stj = jax.jit(rabc.weight_stats)(jnp.asarray(W, jnp.float32))
    for k in st:
        np.testing.assert_allclose(stj[k], st[k], rtol=1e-6)
