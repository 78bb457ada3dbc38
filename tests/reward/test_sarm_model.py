"""SARM model invariants: masking, positional embedding only at slot 0, routing, conditioning."""

import re
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sarm_jax.reward.sarm import StageModel, SubtaskModel
from sarm_jax.reward.sarm_learner import SARMLearner, count_params, make_optimizer, pad_priors

B, W, C, E, S = 4, 7, 1, 16, 5
BACKBONE = dict(d_model=32, num_layers=2, num_heads=4, mlp_dim=64, dropout=0.0)
NUM_STAGES = (3, 5)


def make_batch(seed=0, b=B):
    rng = np.random.default_rng(seed)
    mask = np.ones((b, W), bool)
    mask[:, 1:3] = False  # padding slots
    mask[0, -2:] = False  # absent rewind slots
    return {
        "frames": rng.normal(size=(b, W, C, E)).astype(np.float32),
        "text": rng.normal(size=(b, E)).astype(np.float32),
        "state": rng.normal(size=(b, W, S)).astype(np.float32),
        "mask": mask,
        "protocol": np.array([0, 1, 0, 1][:b], np.int32),
        "stage": rng.integers(0, 3, (b, W)).astype(np.int32),
        "tau": rng.random((b, W)).astype(np.float32),
        "progress": rng.random((b, W)).astype(np.float32),
    }


@pytest.fixture(scope="module")
def learner():
    return SARMLearner.create(jax.random.PRNGKey(0), make_batch(), NUM_STAGES,
                              pad_priors([np.full(3, 1 / 3), np.full(5, 0.2)]), BACKBONE,
                              make_optimizer(1e-3, 1e-3, 100, 5, 1.0), head_dim=16)


def loss_of(learner, batch):
    loss, info = learner.loss(learner.params, batch, jax.random.PRNGKey(1), deterministic=True)
    return float(loss), info


def test_masked_slots_change_neither_loss_nor_valid_outputs(learner):
    batch = make_batch()
    other = {k: v.copy() for k, v in batch.items()}
    m = ~batch["mask"]
    other["frames"][m] = 100.0
    other["state"][m] = -50.0
    other["tau"][m] = 0.123
    other["stage"][m] = 2
    assert loss_of(learner, batch)[0] == pytest.approx(loss_of(learner, other)[0], rel=1e-6)
    p1, p2 = learner.predict(batch)["progress"], learner.predict(other)["progress"]
    np.testing.assert_allclose(np.asarray(p1)[batch["mask"]], np.asarray(p2)[batch["mask"]], atol=1e-5)


def test_only_slot_zero_is_positional(learner):
    batch = make_batch()
    batch["mask"][:] = True
    perm = np.array([0, 3, 1, 6, 2, 5, 4])  # shuffle every slot but the first
    shuffled = {k: (v[:, perm] if v.ndim >= 2 and v.shape[1] == W else v) for k, v in batch.items()}
    out, out_s = learner.predict(batch), learner.predict(shuffled)
    for key in ("tau", "progress", "stage_probs"):
        np.testing.assert_allclose(np.asarray(out[key])[:, perm], np.asarray(out_s[key]), atol=1e-5)
    # Moving the episode-start frame away from slot 0 does change the outputs.
    swap = np.array([1, 0, 2, 3, 4, 5, 6])
    swapped = {k: (v[:, swap] if v.ndim >= 2 and v.shape[1] == W else v) for k, v in batch.items()}
    assert not np.allclose(np.asarray(out["tau"])[:, swap], np.asarray(learner.predict(swapped)["tau"]), atol=1e-4)


def test_each_sample_routes_to_its_own_protocol_head(learner):
    batch = make_batch()
    logits = np.asarray(learner.stage_model.apply({"params": learner.param_tree()["stage"]}, batch))
    assert logits.shape == (B, W, 5)
    assert (logits[batch["protocol"] == 0][..., 3:] < -1e8).all()  # sparse: 3 stages only
    assert (logits[batch["protocol"] == 1] > -1e8).all()
    # A sample's output does not depend on the other samples' protocols.
    flipped = dict(batch, protocol=np.array([0, 0, 1, 1], np.int32))
    logits2 = np.asarray(learner.stage_model.apply({"params": learner.param_tree()["stage"]}, flipped))
    np.testing.assert_allclose(logits2[0], logits[0], atol=1e-5)
    np.testing.assert_allclose(logits2[3], logits[3], atol=1e-5)
    assert not np.allclose(logits2[1][..., :3], logits[1][..., :3], atol=1e-3)  # now the sparse head
    # The prior used for progress is the sample's own protocol's.
    pred = learner.predict(batch)
    per_sample = np.asarray(learner.priors)[batch["protocol"]]
    stage, tau = np.asarray(pred["stage"]), np.asarray(pred["tau"])
    expect = np.take_along_axis(np.cumsum(per_sample, -1) - per_sample, stage, 1) + \
        np.take_along_axis(per_sample, stage, 1) * tau
    np.testing.assert_allclose(np.asarray(pred["progress"]), expect, atol=1e-5)


def test_subtask_model_is_conditioned_on_the_stage(learner):
    batch = make_batch()
    apply = lambda stage: np.asarray(learner.subtask_model.apply(  # noqa: E731
        {"params": learner.param_tree()["subtask"]}, batch, stage))
    assert not np.allclose(apply(np.zeros((B, W), np.int32)), apply(np.ones((B, W), np.int32)), atol=1e-4)
    out = apply(np.zeros((B, W), np.int32))
    assert (out >= 0).all() and (out <= 1).all()


@pytest.mark.parametrize("gt_prob", [1.0, 0.0])
def test_training_conditions_on_truth_or_prediction(learner, gt_prob):
    batch = make_batch()
    lrn = learner.replace(gt_stage_prob=gt_prob)
    _, tau = lrn._forward(lrn.param_tree(), batch, batch, jax.random.PRNGKey(3), True)
    logits = lrn.stage_model.apply({"params": lrn.param_tree()["stage"]}, batch)
    cond = batch["stage"] if gt_prob == 1.0 else np.asarray(jnp.argmax(logits, -1))
    expect = lrn.subtask_model.apply({"params": lrn.param_tree()["subtask"]}, batch, cond)
    np.testing.assert_allclose(np.asarray(tau), np.asarray(expect), atol=1e-6)


def test_update_is_deterministic_and_reduces_loss_on_a_fixed_batch(learner):
    batch = make_batch()
    step = jax.jit(lambda l, b: l.update(b))
    a, b = learner, learner
    first = loss_of(learner, batch)[0]
    for _ in range(30):
        a, _ = step(a, batch)
        b, _ = step(b, batch)
    jax.tree.map(lambda x, y: np.testing.assert_array_equal(np.asarray(x), np.asarray(y)), a.params, b.params)
    assert loss_of(a, batch)[0] < 0.5 * first
    assert int(a.step) == 30


def test_state_only_and_learned_text_variants():
    batch = make_batch()
    batch["text_id"] = np.array([0, 1, 2, 0], np.int32)
    for extra in (dict(encoder="state"), dict(text_vocab=3, use_joint_state=False)):
        lrn = SARMLearner.create(jax.random.PRNGKey(0), batch, NUM_STAGES, pad_priors([np.full(3, 1 / 3), np.full(5, 0.2)]),
                                 dict(BACKBONE, **extra), make_optimizer(1e-3, 0.0, 10, 1, 1.0), head_dim=16)
        assert np.isfinite(loss_of(lrn, batch)[0])
    with pytest.raises(ValueError, match="unknown encoder kind 'vit'"):
        StageModel(NUM_STAGES, dict(BACKBONE, encoder="vit")).init(jax.random.PRNGKey(0), batch)


def test_conv_encoder_on_pixels():
    batch = make_batch()
    batch["frames"] = np.random.default_rng(0).integers(0, 255, (B, W, C, 16, 16, 3), dtype=np.uint8)
    model = SubtaskModel(NUM_STAGES, dict(BACKBONE, encoder="conv"), head_dim=16)
    params = model.init(jax.random.PRNGKey(0), batch, np.zeros((B, W), np.int32))
    assert "ConvFrameEncoder_0" in params["params"]["backbone"]
    out = model.apply(params, batch, np.zeros((B, W), np.int32))
    assert out.shape == (B, W)


@pytest.mark.parametrize("gt_prob", [0.5, 1.0])
def test_fused_backbones_give_the_same_step_as_separate_models(gt_prob):
    """The vmapped two-backbone step is the same computation: loss, gradients, dropout masks."""
    batch = make_batch()
    kw = dict(head_dim=16, gt_stage_prob=gt_prob, prepass="full")
    args = (jax.random.PRNGKey(0), batch, NUM_STAGES, pad_priors([np.full(3, 1 / 3), np.full(5, 0.2)]),
            dict(BACKBONE, dropout=0.2), make_optimizer(1e-3, 1e-3, 100, 5, 1.0))
    plain = SARMLearner.create(*args, **kw)
    fused = SARMLearner.create(*args, fuse_models=True, **kw)
    rng = jax.random.PRNGKey(3)
    (l1, i1), g1 = jax.value_and_grad(plain.loss, has_aux=True)(plain.params, batch, rng)
    (l2, i2), g2 = jax.value_and_grad(fused.loss, has_aux=True)(fused.params, batch, rng)
    assert float(l1) > 0 and float(l1) == pytest.approx(float(l2), rel=1e-5)
    assert float(i1["stage_accuracy"]) == float(i2["stage_accuracy"])
    # The two vectors order the tensors differently (the fused one pairs the backbones).
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6),
                 plain.param_tree(g1), fused.param_tree(g2))
    # Dropout is live: another key gives another loss.
    assert float(fused.loss(fused.params, batch, jax.random.PRNGKey(4))[0]) != pytest.approx(float(l2), rel=1e-6)
    # The fused step is only used for training; prediction is the sequential inference path.
    np.testing.assert_array_equal(np.asarray(plain.predict(batch)["progress"]),
                                  np.asarray(fused.predict(batch)["progress"]))


def test_subset_prepass_conditions_a_fixed_count_and_matches_separate_models():
    """prepass="subset": exactly round((1 - p) * B) rows see the predicted stage, the fused step
    predicts them in inference mode, so without dropout it is the separate models' step."""
    batch = make_batch()
    args = (jax.random.PRNGKey(0), batch, NUM_STAGES, pad_priors([np.full(3, 1 / 3), np.full(5, 0.2)]),
            BACKBONE, make_optimizer(1e-3, 1e-3, 100, 5, 1.0))
    plain = SARMLearner.create(*args, head_dim=16, gt_stage_prob=0.5, prepass="subset")
    fused = SARMLearner.create(*args, head_dim=16, gt_stage_prob=0.5, prepass="subset", fuse_models=True)
    counts = {int(plain._uses_prediction(8, jax.random.PRNGKey(k)).sum()) for k in range(5)}
    assert counts == {4}
    rows = {tuple(np.sort(np.asarray(plain._prediction_rows(8, jax.random.PRNGKey(k))))) for k in range(5)}
    assert len(rows) > 1  # a new choice of rows per key
    for k in range(3):
        rng = jax.random.PRNGKey(k)
        (l1, _), g1 = jax.value_and_grad(plain.loss, has_aux=True)(plain.params, batch, rng)
        (l2, _), g2 = jax.value_and_grad(fused.loss, has_aux=True)(fused.params, batch, rng)
        assert float(l1) == pytest.approx(float(l2), rel=1e-5)
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6),
                     plain.param_tree(g1), fused.param_tree(g2))
    with pytest.raises(ValueError, match="unknown stage pre-pass 'half'"):
        SARMLearner.create(*args, prepass="half")


@pytest.mark.parametrize("flat", [True, False, "packed"])
def test_paired_layout_stores_both_backbones_stacked(flat):
    """The fused learner keeps each backbone tensor of the two models as one [2, ...] block (in
    one vector, as a stacked pytree, or packed), reads back as the ordinary per-model tree, trains as the
    unpaired storage does, and converts to and from the per-tensor checkpoint layout."""
    from sarm_jax.models.param_storage import PairedLayout, as_layout, as_tree_layout
    batch = make_batch()
    args = (jax.random.PRNGKey(0), batch, NUM_STAGES, pad_priors([np.full(3, 1 / 3), np.full(5, 0.2)]),
            BACKBONE, make_optimizer(1e-3, 1e-3, 100, 5, 1.0))
    fused = SARMLearner.create(*args, head_dim=16, fuse_models=True, flat_params=flat)
    tree = SARMLearner.create(*args, head_dim=16, flat_params=False)
    assert isinstance(fused.layout, PairedLayout)
    jax.tree.map(np.testing.assert_array_equal, fused.param_tree(), tree.params)
    rest, pair = fused.layout.unravel_pair(fused.params)
    assert "backbone" not in rest["stage"] and "stage_embed" in rest["subtask"]
    q = pair["block0"]["qkv"]["kernel"]
    np.testing.assert_array_equal(q[1], tree.params["subtask"]["backbone"]["block0"]["qkv"]["kernel"])
    if flat is True:  # contiguous: the stacked tensor is one slice of the vector
        start = int(np.flatnonzero(np.asarray(fused.params) == np.asarray(q).ravel()[0])[0])
        np.testing.assert_array_equal(np.asarray(fused.params)[start:start + q.size], np.asarray(q).ravel())
    elif flat == "packed":  # every tensor of this tiny model is small: all in the vector
        assert fused.params["large"] == () and fused.params["small"].size == count_params(tree.params)
    else:
        assert fused.params["pair"]["block0"]["qkv"]["kernel"].shape == (2,) + q.shape[1:]
    jax.tree.map(np.testing.assert_array_equal, fused.layout.ravel(tree.params), fused.params)
    step = jax.jit(lambda l, b: l.update(b))
    plain = SARMLearner.create(*args, head_dim=16, fuse_models=True, flat_params=flat, pair_backbones=False)
    for _ in range(2):
        fused, i1 = step(fused, batch)
        plain, i2 = step(plain, batch)
    assert float(i1["loss"]) == pytest.approx(float(i2["loss"]), rel=1e-6)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-6), fused.param_tree(), plain.param_tree())
    per_tensor = as_tree_layout(fused)
    assert per_tensor.layout is None
    assert jax.tree.structure(per_tensor.opt_state[1][0].mu) == jax.tree.structure(tree.params)
    back = as_layout(per_tensor, fused.layout)
    jax.tree.map(np.testing.assert_array_equal, back.opt_state, fused.opt_state)
    with pytest.raises(ValueError, match="does not match the flat layout"):
        fused.layout.ravel(tree.params["stage"])
    with pytest.raises(ValueError, match="differ in structure"):
        PairedLayout.of({"a": {"k": {"x": np.ones(2)}}, "b": {"k": {"y": np.ones(2)}}}, ("a", "b"), "k")


def test_flat_parameter_storage_is_the_same_training_as_the_pytree():
    """Flat storage (default) changes where the parameters live, not the step: same loss, same
    gradients and the same parameters after a few AdamW steps as the per-tensor layout."""
    batch = make_batch()
    args = (jax.random.PRNGKey(0), batch, NUM_STAGES, pad_priors([np.full(3, 1 / 3), np.full(5, 0.2)]),
            dict(BACKBONE, dropout=0.1), make_optimizer(1e-3, 1e-3, 100, 2, 1.0))
    flat = SARMLearner.create(*args, head_dim=16, fuse_models=True)
    tree = SARMLearner.create(*args, head_dim=16, fuse_models=True, flat_params=False, pair_backbones=False)
    assert flat.params.ndim == 1 and flat.params.size == count_params(tree.params)
    jax.tree.map(np.testing.assert_array_equal, flat.param_tree(), tree.params)
    rng = jax.random.PRNGKey(5)
    g_flat = jax.grad(lambda p: flat.loss(p, batch, rng)[0])(flat.params)
    g_tree = jax.grad(lambda p: tree.loss(p, batch, rng)[0])(tree.params)
    assert g_flat.shape == flat.params.shape
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-8), flat.param_tree(g_flat), g_tree)
    step = jax.jit(lambda l, b: l.update(b))
    for _ in range(3):
        flat, i_flat = step(flat, batch)
        tree, i_tree = step(tree, batch)
    assert float(i_flat["grad_norm"]) == pytest.approx(float(i_tree["grad_norm"]), rel=1e-5)
    # Adam's normalisation turns float noise in near-zero gradient entries into parameter
    # differences of a fraction of the lr (1e-3), as in the 2-device test.
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-4), flat.param_tree(), tree.params)
    assert tree.param_tree() is tree.params


def test_packed_layout_keeps_large_tensors_and_packs_the_rest():
    """Tensors at or above the threshold stay as they are, in tree order; the others share one
    vector; round trips are exact, optimizer-state leaves are recognised by stored structure, and
    mismatched inputs are refused with the layout's expectation."""
    from sarm_jax.models.param_storage import PackedLayout, store
    tree = {"a": np.arange(12, dtype=np.float32).reshape(3, 4), "b": {"bias": np.ones(3, np.float32),
            "w": np.full((2, 5), 2.0, np.float32)}, "c": np.array([7.0, 8.0], np.float32)}
    layout = PackedLayout.of(tree, threshold=10)
    stored = layout.ravel(tree)
    assert [x.shape for x in stored["large"]] == [(3, 4), (2, 5)]
    np.testing.assert_array_equal(stored["small"], [1, 1, 1, 7, 8])
    back = layout.unravel(stored)
    jax.tree.map(np.testing.assert_array_equal, back, tree)
    assert layout.is_stored(stored) and layout.is_stored(jax.tree.map(jnp.zeros_like, stored))
    assert not layout.is_stored(tree) and not layout.is_stored({"large": stored["large"], "small": np.ones(4)})
    assert layout == PackedLayout.of(tree, threshold=10) and hash(layout) == hash(PackedLayout.of(tree, threshold=10))
    with pytest.raises(ValueError, match=r"'small': \(5,\)"):
        layout.unravel({"large": stored["large"], "small": np.ones(4)})
    with pytest.raises(ValueError, match="does not match the packed layout"):
        layout.ravel({"a": tree["a"]})
    with pytest.raises(ValueError, match="small parameters need one dtype"):
        PackedLayout.of({"a": np.ones(2, np.float32), "b": np.ones(2, np.int32)})
    with pytest.raises(ValueError, match="expected True .one vector., False .per tensor. or 'packed'"):
        store(tree, "half")
    # jit-able both ways (the training step unravels inside jit and the gradient comes back packed).
    g = jax.jit(jax.grad(lambda s: sum(jnp.sum(x ** 2) for x in jax.tree.leaves(layout.unravel(s)))))(stored)
    assert layout.is_stored(g)
    np.testing.assert_array_equal(g["small"], 2 * stored["small"])


@pytest.mark.parametrize("flat", [True, "packed"])
def test_bfloat16_first_moment_converts_to_the_checkpoint_layout(flat):
    """A bf16 Adam first moment (train.adam_mu_dtype) is still recognised as stored parameters:
    the per-tensor (checkpoint) form keeps its dtype, and converting back restores the state."""
    from sarm_jax.models.param_storage import as_layout, as_tree_layout
    batch = make_batch()
    priors = pad_priors([np.full(3, 1 / 3), np.full(5, 0.2)])
    tx = make_optimizer(1e-3, 1e-3, 100, 5, 1.0, mu_dtype=jnp.bfloat16)
    learner = SARMLearner.create(jax.random.PRNGKey(0), batch, NUM_STAGES, priors, BACKBONE, tx, head_dim=16,
                                 fuse_models=True, flat_params=flat)
    learner, _ = jax.jit(lambda l, b: l.update(b))(learner, batch)
    per_tensor = as_tree_layout(learner)
    adam = per_tensor.opt_state[1][0]
    assert jax.tree.structure(adam.mu) == jax.tree.structure(per_tensor.params)
    assert {x.dtype for x in jax.tree.leaves(adam.mu)} == {jnp.dtype(jnp.bfloat16)}
    assert {x.dtype for x in jax.tree.leaves(adam.nu)} == {jnp.dtype(jnp.float32)}
    back = as_layout(per_tensor, learner.layout)
    jax.tree.map(np.testing.assert_array_equal, back.opt_state, learner.opt_state)
    # The stored moments keep their dtypes (a float32 first moment after a resume would change
    # the run's arithmetic: the resumed run would differ from the uninterrupted one).
    assert [x.dtype for x in jax.tree.leaves(back.opt_state)] == [x.dtype for x in jax.tree.leaves(learner.opt_state)]
    assert jnp.dtype(jnp.bfloat16) in {x.dtype for x in jax.tree.leaves(back.opt_state)}


def test_flat_layout_rejects_mismatched_trees_and_vectors():
    from sarm_jax.models.param_storage import FlatLayout
    tree = {"a": np.ones((2, 3), np.float32), "b": {"c": np.arange(4, dtype=np.float32)}}
    layout = FlatLayout.of(tree)
    flat = layout.ravel(tree)
    assert flat.shape == (10,) and layout == FlatLayout.of(tree) and hash(layout) == hash(FlatLayout.of(tree))
    back = layout.unravel(flat)
    np.testing.assert_array_equal(back["b"]["c"], tree["b"]["c"])
    assert back["a"].shape == (2, 3)
    with pytest.raises(ValueError, match=r"expected \(10,\)"):
        layout.unravel(flat[:9])
    with pytest.raises(ValueError, match="does not match the flat layout"):
        layout.ravel({"a": tree["a"]})
    with pytest.raises(ValueError, match="one dtype"):
        FlatLayout.of({"a": np.ones(2, np.float32), "b": np.ones(2, np.int32)})


def test_predict_heads_equals_predict_under_each_protocol(learner):
    batch = make_batch()
    both = np.asarray(learner.predict_heads(batch))
    assert both.shape == (len(NUM_STAGES),) + batch["mask"].shape
    for p in range(len(NUM_STAGES)):
        one = learner.predict(dict(batch, protocol=np.full_like(batch["protocol"], p)))["progress"]
        np.testing.assert_allclose(both[p], np.asarray(one), atol=1e-6)
    assert not np.allclose(both[0], both[1])  # the heads differ, so the check above can fail


def test_large_in_casts_only_the_large_tensors():
    """`grad_dtype`'s view: a packed layout's per-tensor matrices, else floating arrays of
    PACK_BELOW elements or more, in the new dtype; everything else as stored."""
    from sarm_jax.models.param_storage import PACK_BELOW, PackedLayout, large_in
    tree = {"a": np.ones((3, 4), np.float32), "b": np.ones(3, np.float32)}
    layout = PackedLayout.of(tree, threshold=10)
    stored = layout.ravel(tree)
    view = large_in(stored, layout, jnp.bfloat16)
    assert [x.dtype for x in view["large"]] == [jnp.bfloat16] and view["small"].dtype == jnp.float32
    assert large_in(stored, layout, None) is stored
    big = {"w": np.ones(PACK_BELOW, np.float32), "b": np.ones(8, np.float32), "i": np.ones(PACK_BELOW, np.int32)}
    cast = large_in(big, None, jnp.bfloat16)
    assert (cast["w"].dtype, cast["b"].dtype, cast["i"].dtype) == (jnp.bfloat16, jnp.float32, jnp.int32)


def test_bfloat16_gradients_of_the_large_tensors_train_the_float32_parameters():
    """grad_dtype=bfloat16: the backbone matrices' gradients come back in bfloat16 and match
    the float32 gradients to bfloat16 precision; parameters and moments stay float32, and training
    is the float32-gradient run's, value for value."""
    from sarm_jax.models.param_storage import large_in
    batch = make_batch()
    priors = pad_priors([np.full(3, 1 / 3), np.full(5, 0.2)])
    backbone = dict(d_model=512, num_layers=1, num_heads=8, mlp_dim=2048, dropout=0.0, dtype=jnp.bfloat16)
    kw = dict(head_dim=16, fuse_models=True, flat_params="packed")
    tx = make_optimizer(1e-3, 1e-3, 100, 1, 1.0)
    ref = SARMLearner.create(jax.random.PRNGKey(0), batch, NUM_STAGES, priors, backbone, tx, **kw)
    half = SARMLearner.create(jax.random.PRNGKey(0), batch, NUM_STAGES, priors, backbone, tx, grad_dtype="bfloat16",
                              **kw)
    assert len(half.params["large"]) >= 2  # the paired qkv and MLP matrices
    rng = jax.random.PRNGKey(3)
    g32 = jax.grad(lambda p: ref.loss(p, batch, rng)[0])(ref.params)
    g16 = jax.grad(lambda p: half.loss(p, batch, rng)[0])(large_in(half.params, half.layout, half.grad_dtype))
    assert {x.dtype for x in g16["large"]} == {jnp.dtype(jnp.bfloat16)} and g16["small"].dtype == jnp.float32
    for a, b in zip(g32["large"], g16["large"]):
        err = float(jnp.linalg.norm(a - b.astype(jnp.float32)) / jnp.linalg.norm(a))
        assert err < 2e-2, err  # 0 on the CPU: the float32 gradient is the bf16 product's upcast
    step = jax.jit(lambda l, b: l.update(b))
    for _ in range(2):
        ref, _ = step(ref, batch)
        half, info = step(half, batch)
    assert {x.dtype for x in jax.tree.leaves(half.params)} == {jnp.dtype(jnp.float32)}
    assert {x.dtype for x in jax.tree.leaves(half.opt_state[1][0].mu)} == {jnp.dtype(jnp.float32)}
    assert np.isfinite(float(info["grad_norm"]))
    # The same values: the float32 gradient is the bf16 one upcast, and clipping sees float32.
    jax.tree.map(np.testing.assert_array_equal, half.params, ref.params)
    jax.tree.map(np.testing.assert_array_equal, half.opt_state, ref.opt_state)


def test_bfloat16_gradients_leave_a_flat_vector_as_it_is():
    """One flat parameter vector (the GPU storage of unfused models) also holds the heads'
    float32 tensors: grad_dtype casts none of it, so training is the float32 run's."""
    from sarm_jax.models.param_storage import large_in
    batch = make_batch()
    priors = pad_priors([np.full(3, 1 / 3), np.full(5, 0.2)])
    backbone = dict(d_model=512, num_layers=1, num_heads=8, mlp_dim=2048, dropout=0.0, dtype=jnp.bfloat16)
    tx = make_optimizer(1e-3, 1e-3, 100, 1, 1.0)
    runs = []
    for grad_dtype in (None, "bfloat16"):
        learner = SARMLearner.create(jax.random.PRNGKey(0), batch, NUM_STAGES, priors, backbone, tx, head_dim=16,
                                     flat_params=True, grad_dtype=grad_dtype, keep_compute_copy=True)
        assert learner.params.size >= 1 << 20 and learner.compute_copy is None
        assert large_in(learner.params, learner.layout, learner.grad_dtype) is learner.params
        for _ in range(2):
            learner, _ = jax.jit(lambda l, b: l.update(b))(learner, batch)
        runs.append(learner.params)
    np.testing.assert_array_equal(runs[1], runs[0])


def test_kept_compute_copy_trains_the_same_and_is_made_again_on_restore():
    """keep_compute_copy: the bf16 matrices carried between steps are always the cast of the
    float32 ones, training is bit-identical to casting each step, and the checkpoint form drops
    the copy while converting back makes it again."""
    from sarm_jax.models.param_storage import as_layout, as_tree_layout
    batch = make_batch()
    priors = pad_priors([np.full(3, 1 / 3), np.full(5, 0.2)])
    backbone = dict(d_model=512, num_layers=1, num_heads=8, mlp_dim=2048, dropout=0.1, dtype=jnp.bfloat16)
    kw = dict(head_dim=16, fuse_models=True, flat_params="packed", grad_dtype="bfloat16")
    tx = make_optimizer(1e-3, 1e-3, 100, 1, 1.0)
    cast = SARMLearner.create(jax.random.PRNGKey(0), batch, NUM_STAGES, priors, backbone, tx, **kw)
    kept = SARMLearner.create(jax.random.PRNGKey(0), batch, NUM_STAGES, priors, backbone, tx, keep_compute_copy=True,
                              **kw)
    assert cast.compute_copy is None and len(kept.compute_copy) == len(kept.params["large"])
    step = jax.jit(lambda l, b: l.update(b))
    for _ in range(2):
        cast, _ = step(cast, batch)
        kept, _ = step(kept, batch)
    jax.tree.map(np.testing.assert_array_equal, kept.params, cast.params)
    for c, p in zip(kept.compute_copy, kept.params["large"]):
        assert c.dtype == jnp.bfloat16
        np.testing.assert_array_equal(np.asarray(c, np.float32), np.asarray(p.astype(jnp.bfloat16), np.float32))
    saved = as_tree_layout(kept)
    assert saved.compute_copy is None and saved.layout is None
    back = as_layout(saved, kept.layout)
    jax.tree.map(np.testing.assert_array_equal, back.compute_copy, kept.compute_copy)


def test_unknown_attention_is_refused_with_the_choices():
    from sarm_jax.models.transformer import EncoderBlock
    from sarm_jax.reward.sarm import ATTENTION
    x = jnp.zeros((2, 5, 32), jnp.float32)
    key_mask = jnp.ones((2, 5), bool)
    assert ATTENTION == ("xla", "cudnn")
    with pytest.raises(ValueError, match=r"unknown attention 'flash'; expected one of \('xla', 'cudnn'\)"):
        EncoderBlock(32, 4, 64, attention="flash").init(jax.random.PRNGKey(0), x, key_mask, True)


def test_attention_keys_lengths_equals_masking_in_place():
    """attention_keys="lengths" (valid tokens moved to the front, per-sample key lengths instead of
    a mask) has the same parameters, outputs and gradients as masking in place, and masked slots
    still change nothing; an unknown value is refused with the choices."""
    from sarm_jax.models.transformer import Backbone
    batch = make_batch()
    batch["mask"][0, :3] = False  # invalid slots before valid ones: the order really changes
    inputs = {k: jnp.asarray(batch[k]) for k in ("frames", "text", "state", "mask")}
    models = {keys: Backbone(**BACKBONE, encoder="clip", attention_keys=keys) for keys in ("mask", "lengths")}
    params = models["mask"].init(jax.random.PRNGKey(0), inputs)
    assert jax.tree.structure(params) == jax.tree.structure(models["lengths"].init(jax.random.PRNGKey(0), inputs))
    out = {keys: m.apply(params, inputs) for keys, m in models.items()}
    valid = np.asarray(batch["mask"])
    np.testing.assert_allclose(np.asarray(out["lengths"])[valid], np.asarray(out["mask"])[valid], rtol=1e-5, atol=1e-5)

    def loss(p, keys, x):
        return jnp.sum(jnp.where(x["mask"][..., None], models[keys].apply(p, x), 0.0) ** 2)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5),
                 jax.grad(loss)(params, "lengths", inputs), jax.grad(loss)(params, "mask", inputs))
    other = dict(inputs, frames=inputs["frames"].at[~inputs["mask"]].set(100.0))
    np.testing.assert_allclose(loss(params, "lengths", other), loss(params, "lengths", inputs), rtol=1e-6)
    # Training mode (dropout) runs through the reordered sequence too.
    drop = Backbone(**{**BACKBONE, "dropout": 0.5}, encoder="clip", attention_keys="lengths")
    y = drop.apply(params, inputs, None, False, rngs={"dropout": jax.random.PRNGKey(1)})
    assert y.shape == out["mask"].shape and not np.allclose(np.asarray(y), np.asarray(out["mask"]))
    with pytest.raises(ValueError, match=r"unknown attention_keys 'bias'; expected one of \('mask', 'lengths'\)"):
        Backbone(**BACKBONE, encoder="clip", attention_keys="bias").init(jax.random.PRNGKey(0), inputs)


def test_attention_without_key_and_value_biases_spans_the_same_functions():
    """attention_biases="q"/"qv": a model with key and value biases equals one without them, its
    query bias kept and its value bias folded into the output projection's bias (the key bias's
    gradient is exactly zero); an unknown value is refused with the choices."""
    from sarm_jax.models.transformer import Backbone
    from sarm_jax.reward.sarm import ATTENTION_BIASES
    batch = make_batch()
    batch["mask"][0, :3] = False
    inputs = {k: jnp.asarray(batch[k]) for k in ("frames", "text", "state", "mask")}
    full = Backbone(**BACKBONE, encoder="clip")
    params = full.init(jax.random.PRNGKey(0), inputs)
    # Non-zero biases (they start at zero): the equivalence must not rest on them being zero.
    noisy = jax.tree_util.tree_map_with_path(
        lambda path, x: x + 0.5 * jax.random.normal(jax.random.PRNGKey(len(path)), x.shape)
        if "qkv" in str(path) and "bias" in str(path) else x, params)
    want = full.apply(noisy, inputs)

    def loss(p, x):
        return jnp.sum(jnp.where(x["mask"][..., None], full.apply(p, x), 0.0) ** 2)
    key_grads = [np.asarray(g["qkv"]["bias"][1]) for name, g in jax.grad(loss)(noisy, inputs)["params"].items()
                 if name.startswith("block")]
    assert key_grads and all(np.abs(g).max() < 1e-4 for g in key_grads)
    assert ATTENTION_BIASES == ("qkv", "qv", "q")
    for biases in ("qv", "q"):
        model = Backbone(**BACKBONE, encoder="clip", attention_biases=biases)
        moved = jax.tree.map(lambda x: x, noisy["params"])
        for name, block in moved.items():
            if not name.startswith("block"):
                continue
            b = block["qkv"].pop("bias")
            block["q_bias"] = b[0]
            if biases == "qv":
                block["v_bias"] = b[2]
            else:
                block["out"]["bias"] = block["out"]["bias"] + jnp.einsum("hd,hde->e", b[2], block["out"]["kernel"])
        got = model.apply({"params": moved}, inputs)
        assert jax.tree.structure({"params": moved}) == jax.tree.structure(model.init(jax.random.PRNGKey(0), inputs))
        np.testing.assert_allclose(np.asarray(got)[batch["mask"]], np.asarray(want)[batch["mask"]],
                                   rtol=2e-4, atol=2e-5)
    with pytest.raises(ValueError, match=r"unknown attention_biases 'k'; expected one of \('qkv', 'qv', 'q'\)"):
        Backbone(**BACKBONE, encoder="clip", attention_biases="k").init(jax.random.PRNGKey(0), inputs)


def test_fused_step_with_key_lengths_matches_masking():
    """The fused training step (vmapped backbones, bf16, packed storage, stage pre-pass) with
    attention_keys="lengths" has the masking step's loss and gradient to bf16 precision."""
    batch = make_batch()
    batch["mask"][:, 0] = False
    priors = pad_priors([np.full(3, 1 / 3), np.full(5, 0.2)])
    out = {}
    for keys in ("mask", "lengths"):
        learner = SARMLearner.create(jax.random.PRNGKey(0), batch, NUM_STAGES, priors,
                                     {**BACKBONE, "attention_keys": keys, "dtype": jnp.bfloat16},
                                     make_optimizer(1e-3, 1e-3, 100, 1, 1.0), head_dim=16, fuse_models=True,
                                     flat_params="packed", gt_stage_prob=0.5)
        (loss, _), grads = jax.value_and_grad(learner.loss, has_aux=True)(learner.params, batch,
                                                                           jax.random.PRNGKey(1), True)
        out[keys] = (float(loss), jnp.concatenate([jnp.ravel(g) for g in jax.tree.leaves(grads)]))
    (l1, g1), (l2, g2) = out["mask"], out["lengths"]
    assert l2 == pytest.approx(l1, rel=2e-2)
    assert float(jnp.linalg.norm(g2 - g1) / jnp.linalg.norm(g1)) < 5e-2


@pytest.mark.parametrize("kind, keys", [("sarm", "mask"), ("sarm", "lengths"), ("rewind", "mask")])
def test_cudnn_training_step_lowers_for_cuda(monkeypatch, kind, keys):
    """The bf16 training step and the labelling pass with cuDNN attention pass jax's cuDNN checks
    and lower for CUDA here (no GPU: jax's cuDNN version and compute-capability probes answer as
    an H100's would).  One fused attention call per layer and pass: SARM's fused step has the
    stage pre-pass, forward and backward, the two backbones folded into one call; labelling has
    the stage and subtask forwards.  Session 10 found here that jax checks even lengths for every
    cuDNN training call (with or without a bias), which the key lengths did not pad to."""
    fa = pytest.importorskip("jax._src.cudnn.fused_attention_stablehlo")
    for name in ("cuda_versions", "check_compute_capability", "is_cuda_compute_capability_equal"):
        if not hasattr(fa, name):
            pytest.skip(f"jax's cuDNN attention module has no {name} (jax {jax.__version__}): update the probes")
    monkeypatch.setattr(fa, "cuda_versions", types.SimpleNamespace(cudnn_get_version=lambda: 91000))
    monkeypatch.setattr(fa, "check_compute_capability", lambda capability: True)
    monkeypatch.setattr(fa, "is_cuda_compute_capability_equal", lambda capability: False)
    from sarm_jax.reward.rewind import ReWiNDLearner
    batch = make_batch()
    assert (1 + W * (C + 1)) % 2 == 1  # an odd sequence length: the padding is exercised
    priors = pad_priors([np.full(3, 1 / 3), np.full(5, 0.2)])
    backbone = {**BACKBONE, "d_model": 64, "num_heads": 2, "dropout": 0.1, "dtype": jnp.bfloat16,
                "attention": "cudnn", "attention_keys": keys}
    tx = make_optimizer(1e-3, 1e-3, 100, 1, 1.0)
    # Shapes only: running the model here (its initialization included) would need the GPU.
    if kind == "sarm":
        learner = jax.eval_shape(lambda: SARMLearner.create(
            jax.random.PRNGKey(0), batch, NUM_STAGES, priors, backbone, tx, head_dim=16, fuse_models=True,
            flat_params="packed", gt_stage_prob=0.5, grad_dtype=jnp.bfloat16, keep_compute_copy=True))
    else:
        learner = jax.eval_shape(lambda: ReWiNDLearner.create(jax.random.PRNGKey(0), batch, backbone, tx, 16))
    fwd, bwd = (("fmhaScaleBiasSoftmax", "fmhaScaleBiasSoftmaxBackward") if keys == "mask"
                else ("fmhaSoftmax", "fmhaSoftmaxBackward"))
    layers = BACKBONE["num_layers"]
    forwards = 2 if kind == "sarm" else 1

    def cudnn_calls(fn, *args):
        text = jax.jit(fn).trace(*args).lower(lowering_platforms=("cuda",)).as_text()
        return sorted(re.findall(r"custom_call @__cudnn\$(fmha\w*)\(", text))

    assert cudnn_calls(lambda l, b: l.update(b), learner, batch) == sorted(
        [fwd] * forwards * layers + [bwd] * layers)
    inputs = {k: v for k, v in batch.items() if k in ("frames", "text", "state", "mask", "protocol")}
    assert cudnn_calls(lambda l, x: l.predict_heads(x), learner, inputs) == [fwd] * forwards * layers


def test_batched_like_carries_the_vmap_batching_and_keeps_the_values():
    """The mask/lengths handed to cuDNN attention inside the fused (vmapped) backbone pair must be
    batched like the queries (jax's batching rule reshapes them to the queries' folded batch)."""
    from sarm_jax.reward.sarm import batched_like
    lengths = jnp.array([3, 1, 4], jnp.int32)
    ref = jnp.full((2, 5), jnp.nan)  # the other branch's values never show, NaN included
    np.testing.assert_array_equal(batched_like(lengths, ref[0]), lengths)
    out = jax.vmap(lambda r: batched_like(lengths, r))(ref)
    np.testing.assert_array_equal(out, np.stack([lengths, lengths]))
    jax.vmap(lambda r: lengths, out_axes=None)(ref)  # unbatched: may leave the vmapped axis out
    with pytest.raises(ValueError, match="out_axes"):
        jax.vmap(lambda r: batched_like(lengths, r), out_axes=None)(ref)  # batched: may not
