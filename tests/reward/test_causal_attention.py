"""Slot-causal attention of the backbone: order is visible, the future and masked slots are not.

Windows follow `sarm_jax.data.sampling`: slot 0 is the episode start, slots 1..N the
observation frames ending at t, slots N+1..N+R the rewind frames t-G, t-2G, ...  Several tests
also run the same check under a bidirectional mask, to show that they detect what the causal
mask adds.  The loss and the heads' outputs under masking: test_sarm_model.py
(test_masked_slots_change_neither_loss_nor_valid_outputs, with padding slots inside the window)."""

import jax
import numpy as np
import pytest

import sarm_jax.models.transformer as transformer
from sarm_jax.models.transformer import Backbone, slot_causal_mask

pytestmark = pytest.mark.compile_bound

N, R = 4, 2
W = 1 + N + R
B, C, E, S = 3, 2, 16, 5
BACKBONE = dict(d_model=32, num_layers=2, num_heads=4, mlp_dim=64, dropout=0.0)


def window(seed=0, b=B):
    """Episode frames 0..N (frame k at observation slot k, t = frame N), rewind slots showing
    frames N-1, N-2; every slot valid."""
    rng = np.random.default_rng(seed)
    frames = rng.normal(size=(b, N + 1, C, E)).astype(np.float32)
    state = rng.normal(size=(b, N + 1, S)).astype(np.float32)
    shown = np.concatenate([np.arange(N + 1), N - 1 - np.arange(R)])  # frame index of each slot
    return {
        "frames": frames[:, shown], "state": state[:, shown],
        "text": rng.normal(size=(b, E)).astype(np.float32),
        "mask": np.ones((b, W), bool),
    }


@pytest.fixture(scope="module")
def backbone():
    model = Backbone(**BACKBONE)
    params = model.init(jax.random.PRNGKey(0), window())
    return lambda inputs, cond=None: np.asarray(model.apply(params, inputs, cond))


def bidirectional(slot_mask, tokens_per_slot):
    key_valid = np.concatenate([np.ones((slot_mask.shape[0], 1), bool),
                                np.repeat(np.asarray(slot_mask), tokens_per_slot, axis=1)], axis=1)
    t = key_valid.shape[1]
    return np.broadcast_to(key_valid[:, None, None, :], (key_valid.shape[0], 1, t, t))


def test_the_mask_rule():
    slot_mask = np.array([[True, False, True]])
    got = np.asarray(slot_causal_mask(slot_mask, 2))[0, 0]  # [text, s0 s0, s1 s1, s2 s2]
    slot_of = np.array([0, 0, 0, 1, 1, 2, 2])
    key_valid = np.array([True, True, True, False, False, True, True])
    want = (slot_of[None, :] <= slot_of[:, None]) & key_valid[None, :]
    np.testing.assert_array_equal(got, want)
    assert got.shape == (7, 7)
    assert got[0].tolist() == [True, True, True, False, False, False, False]  # text: itself and slot 0
    assert got[:, 0].all()  # every token reads the text


@pytest.mark.parametrize("causal", [True, False])
def test_a_rewind_slot_differs_from_the_observation_slot_of_its_frame(backbone, causal, monkeypatch):
    if not causal:
        monkeypatch.setattr(transformer, "slot_causal_mask", bidirectional)
    out = backbone(window())
    for j in range(R):  # rewind slot N+1+j shows frame N-1-j, observation slot N-1-j
        gap = np.abs(out[:, N + 1 + j] - out[:, N - 1 - j]).max()
        if causal:
            assert gap > 1e-2
        else:  # bidirectional: permutation-equivariant, the rewind slot duplicates its copy
            assert gap < 1e-5


@pytest.mark.parametrize("causal", [True, False])
def test_time_reversing_the_observations_changes_the_current_frame(backbone, causal, monkeypatch):
    if not causal:
        monkeypatch.setattr(transformer, "slot_causal_mask", bidirectional)
    batch = window()
    batch["mask"][:, N + 1:] = False  # observation slots only
    rev = np.concatenate([[0], np.arange(N, 0, -1), np.arange(N + 1, W)])
    reversed_ = {k: (v[:, rev] if np.ndim(v) >= 2 and v.shape[1] == W else v) for k, v in batch.items()}
    # The current frame t sits at slot N, and at slot 1 once reversed.
    gap = np.abs(backbone(batch)[:, N] - backbone(reversed_)[:, 1]).max()
    assert gap > 1e-2 if causal else gap < 1e-5


def test_a_slot_does_not_see_later_slots(backbone):
    batch = window()
    cond = np.random.default_rng(1).normal(size=(B, W, BACKBONE["d_model"])).astype(np.float32)
    base = backbone(batch, cond)
    for j in range(1, W):
        other = {k: v.copy() for k, v in batch.items()}
        other["frames"][:, j] += 3.0
        other["state"][:, j] -= 2.0
        other_cond = cond.copy()
        other_cond[:, j] += 1.0
        out = backbone(other, other_cond)
        np.testing.assert_allclose(out[:, :j], base[:, :j], atol=1e-6)
        assert np.abs(out[:, j:] - base[:, j:]).max() > 1e-3  # the slot itself and later ones do


def test_masked_slots_change_nothing_at_the_backbone(backbone):
    batch = window()
    batch["mask"][:, 1:3] = False  # padding before the episode start
    batch["mask"][0, -1] = False  # an absent rewind slot
    other = {k: v.copy() for k, v in batch.items()}
    other["frames"][~batch["mask"]] = 100.0
    other["state"][~batch["mask"]] = -50.0
    a, b = backbone(batch), backbone(other)
    np.testing.assert_allclose(a[batch["mask"]], b[batch["mask"]], atol=1e-5)
