"""The device replay buffer: masked inserts fill consecutive slots, the ring wraps with exact
pointers and counts, more rows than slots keep the last ones, sampling draws only filled slots,
and mixed batches put the buffer rows in front of the offline ones."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sarm_jax.rl import replay
from sarm_jax.rl.replay import ReplayBuffer

N_OBS, D, H, A = 2, 3, 4, 2
insert = jax.jit(replay.insert)


def rows(values):
    """A batch whose every field holds each row's value (reward = value, obs all = value, ...)."""
    v = jnp.asarray(values, jnp.float32)
    n = v.shape[0]
    return {"obs": jnp.broadcast_to(v[:, None, None], (n, N_OBS, D)),
            "next_obs": jnp.broadcast_to(-v[:, None, None], (n, N_OBS, D)),
            "action": jnp.broadcast_to(v[:, None, None], (n, H, A)), "reward": v, "discount": 0.5 * v,
            "not_done": jnp.ones_like(v)}


def empty(capacity):
    return ReplayBuffer.create(capacity, rows(np.zeros(1)))


def test_masked_insert_fills_consecutive_slots_and_wraps():
    buf = empty(5)
    assert buf.data["obs"].shape == (5, N_OBS, D) and buf.data["action"].shape == (5, H, A)
    buf = insert(buf, rows([1, 2, 3, 4]), jnp.array([True, False, True, True]))
    assert (int(buf.ptr), int(buf.size), int(buf.inserted)) == (3, 3, 3)
    np.testing.assert_array_equal(buf.data["reward"], [1, 3, 4, 0, 0])
    np.testing.assert_array_equal(buf.data["next_obs"][:, 0, 0], [-1, -3, -4, 0, 0])
    buf = insert(buf, rows([5, 6, 7, 8]), jnp.array([True, True, False, True]))  # 3 rows: slots 3, 4, 0
    assert (int(buf.ptr), int(buf.size), int(buf.inserted)) == (1, 5, 6)
    np.testing.assert_array_equal(buf.data["reward"], [8, 3, 4, 5, 6])
    np.testing.assert_array_equal(buf.data["discount"], [4, 1.5, 2, 2.5, 3])
    buf = insert(buf, rows([9, 10]), jnp.zeros(2, bool))  # nothing masked in: nothing moves
    assert (int(buf.ptr), int(buf.size), int(buf.inserted)) == (1, 5, 6)
    buf = insert(buf, rows([11]), None)
    assert (int(buf.ptr), int(buf.size)) == (2, 5) and float(buf.data["reward"][1]) == 11


def test_more_rows_than_slots_keep_the_last_ones():
    buf = insert(empty(3), rows([0]), None)  # ptr 1
    buf = insert(buf, rows(np.arange(1, 8)), jnp.array([1, 1, 0, 1, 1, 1, 1], bool))  # 6 rows: 1 2 4 5 6 7
    assert (int(buf.ptr), int(buf.size), int(buf.inserted)) == (1, 3, 7)
    # Rows 5, 6, 7 are the last three; they take slots (1 + 3), (1 + 4), (1 + 5) mod 3 = 1, 2, 0.
    np.testing.assert_array_equal(buf.data["reward"], [7, 5, 6])


def test_sample_draws_only_filled_slots_uniformly():
    buf = insert(empty(100), rows([1, 2, 3]), None)
    out = replay.sample(buf, jax.random.PRNGKey(0), 3000)
    vals, counts = np.unique(np.asarray(out["reward"]), return_counts=True)
    np.testing.assert_array_equal(vals, [1, 2, 3])
    assert counts.min() > 900  # about 1000 each
    np.testing.assert_array_equal(out["obs"][:, 0, 0], out["reward"])  # whole rows travel together
    np.testing.assert_array_equal(out["action"][:, -1, -1], out["reward"])
    same = replay.sample(buf, jax.random.PRNGKey(0), 3000)
    np.testing.assert_array_equal(same["reward"], out["reward"])


def test_split_and_mixed_batches():
    assert replay.split_batch(256, 0.5) == (128, 128)
    assert replay.split_batch(10, 0.25) == (2, 8)  # round(2.5) = 2
    assert replay.split_batch(8, 0.0) == (0, 8) and replay.split_batch(8, 1.0) == (8, 0)
    with pytest.raises(ValueError, match=r"online_fraction must lie in \[0, 1\]"):
        replay.split_batch(8, 1.5)
    buf = insert(empty(4), rows([7, 7]), None)
    offline = {k: np.asarray(v) for k, v in rows([-1, -2, -3]).items()}
    mixed = replay.sample_mixed(buf, jax.random.PRNGKey(1), offline, 2)
    np.testing.assert_array_equal(mixed["reward"], [7, 7, -1, -2, -3])
    assert mixed["obs"].shape == (5, N_OBS, D) and set(mixed) == set(buf.data)
    np.testing.assert_array_equal(replay.sample_mixed(buf, jax.random.PRNGKey(1), offline, 0)["reward"], [-1, -2, -3])
    np.testing.assert_array_equal(replay.sample_mixed(buf, jax.random.PRNGKey(1), None, 3)["reward"], [7, 7, 7])


def test_errors():
    with pytest.raises(ValueError, match="capacity must be >= 1"):
        ReplayBuffer.create(0, rows([1]))
    with pytest.raises(ValueError, match=r"lacks \['not_done'\]"):
        ReplayBuffer.create(4, {k: v for k, v in rows([1]).items() if k != "not_done"})
    with pytest.raises(ValueError, match=r"mask has shape \(3,\), expected \(2,\)"):
        replay.insert(empty(4), rows([1, 2]), jnp.ones(3, bool))
    bad = dict(rows([1, 2]), action=jnp.zeros((2, H + 1, A)))
    with pytest.raises(ValueError, match="field 'action' has rows of shape"):
        replay.insert(empty(4), bad, None)
