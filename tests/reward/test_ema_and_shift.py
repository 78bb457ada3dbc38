"""The reward learners' parameter EMA (`model.ema_decay`) and training-frame shift (`train.random_shift`)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sarm_jax.models.param_storage import PairedLayout, as_layout, as_tree_layout
from sarm_jax.reward.augment import random_shift
from sarm_jax.reward.rewind import ReWiNDLearner
from sarm_jax.reward.sarm_learner import SARMLearner, inference_params, make_optimizer, pad_priors

pytestmark = pytest.mark.compile_bound

B, W, C, S, HW = 3, 5, 2, 4, 8
BACKBONE = dict(d_model=16, num_layers=1, num_heads=2, mlp_dim=32, dropout=0.0, encoder="conv")
NUM_STAGES = (2,)


def pixel_batch(seed=0):
    rng = np.random.default_rng(seed)
    return {
        "frames": rng.integers(0, 255, (B, W, C, HW, HW, 3), dtype=np.uint8),
        "text": rng.normal(size=(B, 16)).astype(np.float32),
        "state": rng.normal(size=(B, W, S)).astype(np.float32),
        "mask": np.ones((B, W), bool),
        "protocol": np.zeros(B, np.int32),
        "stage": rng.integers(0, 2, (B, W)).astype(np.int32),
        "tau": rng.random((B, W)).astype(np.float32),
        "progress": rng.random((B, W)).astype(np.float32),
    }


def sarm(**kw):
    return SARMLearner.create(jax.random.PRNGKey(0), pixel_batch(), NUM_STAGES, pad_priors([np.full(2, 0.5)]),
                              BACKBONE, make_optimizer(1e-2, 0.0, 50, 1, 0.0), head_dim=8, **kw)


def test_random_shift_crops_one_offset_per_window_and_camera_from_the_edge_padded_frames():
    frames = np.random.default_rng(1).integers(0, 255, (4, W, C, HW, HW, 3), dtype=np.uint8)
    pad = 2
    out = np.asarray(random_shift(jnp.asarray(frames), jax.random.PRNGKey(3), pad))
    assert out.shape == frames.shape and out.dtype == np.uint8
    padded = np.pad(frames, ((0, 0), (0, 0), (0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    offsets = set()
    for b in range(4):
        for c in range(C):
            # The one offset that reproduces every slot of this window's camera.
            found = [(dy, dx) for dy in range(2 * pad + 1) for dx in range(2 * pad + 1)
                     if np.array_equal(out[b, :, c], padded[b, :, c, dy:dy + HW, dx:dx + HW])]
            assert found, (b, c)
            offsets.add(found[0])
    assert len(offsets) > 1  # the draws differ between windows and cameras
    np.testing.assert_array_equal(np.asarray(random_shift(jnp.asarray(frames), jax.random.PRNGKey(3), 0)), frames)


def test_shift_changes_the_training_step_only():
    batch = pixel_batch()
    # Jitted: the conv encoder's step run op by op takes minutes on the CPU.
    step, evaluate = jax.jit(lambda l, b: l.update(b)), jax.jit(lambda l, b: l.evaluate(b))
    plain, shifted = sarm(), sarm(random_shift=2)
    (_, i1), (_, i2) = step(plain, batch), step(shifted, batch)
    assert float(i1["loss"]) != pytest.approx(float(i2["loss"]), rel=1e-6)
    # Evaluation and prediction see the frames as they are.
    assert float(evaluate(plain, batch)["loss"]) == pytest.approx(float(evaluate(shifted, batch)["loss"]), rel=1e-6)
    # The step draws the same dropout and conditioning with or without the shift: on frames that
    # shifting cannot change (one colour), the two steps are equal.
    flat = {**batch, "frames": np.full_like(batch["frames"], 77)}
    (_, f1), (_, f2) = step(plain, flat), step(shifted, flat)
    assert float(f1["loss"]) == pytest.approx(float(f2["loss"]), rel=1e-6)


def _steps(learner, n):
    step = jax.jit(lambda l, b: l.update(b))
    history = []
    for k in range(n):
        learner, _ = step(learner, pixel_batch(k))
        history.append(learner.params)
    return learner, history


def test_ema_follows_the_parameters_with_a_warmed_up_decay_and_serves_inference():
    decay = 0.9
    learner = sarm(ema_decay=decay)
    start = learner.params
    assert sarm().ema_params is None
    np.testing.assert_array_equal(jax.tree.leaves(learner.ema_params)[0], jax.tree.leaves(start)[0])
    learner, history = _steps(learner, 4)
    expect = start
    for k, params in enumerate(history):
        d = min(decay, (1 + k) / (10 + k))
        expect = jax.tree.map(lambda e, p: d * e + (1 - d) * p, expect, params)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7), learner.ema_params, expect)
    assert inference_params(learner) is learner.ema_params
    # Prediction and evaluation read the EMA: the same as a learner whose parameters are the EMA.
    raw = learner.replace(ema_params=None)
    as_ema = raw.replace(params=learner.ema_params)
    batch = pixel_batch(9)
    np.testing.assert_allclose(learner.predict(batch)["progress"], as_ema.predict(batch)["progress"], rtol=1e-6)
    assert float(learner.evaluate(batch)["loss"]) == pytest.approx(float(as_ema.evaluate(batch)["loss"]), rel=1e-6)
    assert not np.allclose(learner.predict(batch)["progress"], raw.predict(batch)["progress"])


def test_ema_survives_the_checkpoint_layout_of_the_fused_learner():
    fused = sarm(ema_decay=0.99, fused=True)
    fused, _ = _steps(fused, 2)
    tree = as_tree_layout(fused)
    assert tree.layout is None and jax.tree.structure(tree.ema_params) == jax.tree.structure(tree.params)
    back = as_layout(tree, fused.layout)
    jax.tree.map(np.testing.assert_array_equal, back.ema_params, fused.ema_params)
    assert isinstance(fused.layout, PairedLayout)


def test_rewind_keeps_an_ema_too_and_bad_decays_are_refused():
    batch = pixel_batch()
    r = ReWiNDLearner.create(jax.random.PRNGKey(0), batch, BACKBONE, make_optimizer(1e-2, 0.0, 50, 1, 0.0),
                             head_dim=8, ema_decay=0.5, random_shift=1)
    step = jax.jit(lambda l, b: l.update(b))
    r2, _ = step(r, batch)
    r2, _ = step(r2, batch)  # the first step's learning rate is 0 (warmup)
    assert r2.ema_params is not None and r2.random_shift == 1
    differ = jax.tree.map(lambda e, p: not np.array_equal(e, p), r2.ema_params, r2.params)
    assert any(jax.tree.leaves(differ))
    with pytest.raises(ValueError, match=r"model.ema_decay must be in \[0, 1\), got 1.0"):
        sarm(ema_decay=1.0)
