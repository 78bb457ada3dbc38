"""SARM model invariants: masking, positional embedding only at slot 0, routing, conditioning."""

import re
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sarm_jax.reward.sarm import StageModel, SubtaskModel
from sarm_jax.reward.sarm_learner import SARMLearner, count_params, make_optimizer, pad_priors

pytestmark = pytest.mark.compile_bound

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
    """Valid slots' outputs depend on the order of the valid slots, not on their slot indices:
    moving the masked slots elsewhere, the valid ones keeping their order, changes nothing.
    (Attention is slot-causal, so reordering valid slots does change outputs; see
    test_causal_attention.py.)"""
    batch = make_batch()
    batch["mask"][:] = True
    batch["mask"][:, 2:4] = False
    move = np.array([0, 1, 4, 5, 2, 3, 6])  # new slots 2, 3 <- valid 4, 5; new 4, 5 <- masked 2, 3
    moved = {k: (v[:, move] if v.ndim >= 2 and v.shape[1] == W else v) for k, v in batch.items()}
    valid = moved["mask"]
    out, out_m = learner.predict(batch), learner.predict(moved)
    for key in ("tau", "progress", "stage_probs"):
        np.testing.assert_allclose(np.asarray(out[key])[:, move][valid], np.asarray(out_m[key])[valid], atol=1e-5)
    # The episode-start embedding is used.
    tree = learner.param_tree()["stage"]
    start = tree["backbone"]["start_pos_embed"]
    flat = {**tree, "backbone": {**tree["backbone"], "start_pos_embed": jnp.zeros_like(start)}}
    logits, logits_flat = (np.asarray(learner.stage_model.apply({"params": p}, batch)) for p in (tree, flat))
    assert not np.allclose(logits, logits_flat, atol=1e-4)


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


def test_env_state_encoder_embeds_the_simulator_state_per_frame():
    """encoder "env_state": each slot's environment state [B, W, P], through a 2-layer MLP, takes
    an image feature's place beside the joint state.  Masked slots change nothing, a valid slot's
    state changes the output, and the fused GPU loss (both backbones, embeddings included, stacked
    and vmapped) is the separate models' loss."""
    from sarm_jax.models.param_storage import PairedLayout, as_layout
    from sarm_jax.reward.sarm import env_state_dim
    batch = make_batch()
    del batch["frames"], batch["text"]
    batch["text_id"] = np.array([0, 1, 2, 0], np.int32)
    batch["env_state"] = np.random.default_rng(1).normal(size=(B, W, 6)).astype(np.float32)
    args = (jax.random.PRNGKey(0), batch, NUM_STAGES, pad_priors([np.full(3, 1 / 3), np.full(5, 0.2)]),
            dict(BACKBONE, encoder="env_state", env_hidden=8, text_vocab=3), make_optimizer(1e-3, 1e-3, 100, 5, 1.0))
    # Created and evaluated under jit: one compile each, not one per op.
    plain = jax.jit(lambda: SARMLearner.create(*args, head_dim=16))()
    stage = plain.params["stage"]["backbone"]
    assert stage["env_embed"]["dense0"]["kernel"].shape == (6, 8)
    assert stage["env_embed"]["dense1"]["kernel"].shape == (8, 8)
    assert stage["transformer"]["visual_proj"]["kernel"].shape == (8, BACKBONE["d_model"])
    assert env_state_dim(plain.params) == 6
    assert env_state_dim({"backbone": {"visual_proj": {"kernel": np.zeros((4, 4))}}}) is None
    predict = jax.jit(lambda l, x: l.predict(x)["progress"])
    y = np.asarray(predict(plain, batch))
    other = {k: v.copy() for k, v in batch.items()}
    other["env_state"][~batch["mask"]] = 100.0
    np.testing.assert_allclose(np.asarray(predict(plain, other))[batch["mask"]], y[batch["mask"]], atol=1e-5)
    other["env_state"][:, -3] += 1.0  # a valid slot of every window
    assert not np.allclose(np.asarray(predict(plain, other))[:, -3], y[:, -3], atol=1e-4)
    # The fused learner of the same parameters, as SARMLearner.create(fused=True) stores them.
    fused = as_layout(plain, PairedLayout.of(plain.params, ("stage", "subtask"), "backbone"))
    assert fused.fused and env_state_dim(fused.param_tree()) == 6
    loss = jax.jit(lambda l, b: l.loss(l.params, b, jax.random.PRNGKey(3))[0])
    expect = float(loss(plain, batch))
    assert expect > 0 and float(loss(fused, batch)) == pytest.approx(expect, rel=1e-5)
    # ReWiND's single progress model reads the same inputs through the same backbone.
    from sarm_jax.reward.rewind import ReWiNDLearner
    rewind = jax.jit(lambda: ReWiNDLearner.create(jax.random.PRNGKey(0), batch, args[4], args[5], head_dim=16))()
    assert rewind.params["backbone"]["env_embed"]["dense0"]["kernel"].shape == (6, 8)
    assert np.asarray(jax.jit(lambda l, x: l.predict(x)["progress"])(rewind, batch)).shape == (B, W)


def _args(backbone=BACKBONE, mu_dtype=None, warmup=5):
    return (jax.random.PRNGKey(0), make_batch(), NUM_STAGES, pad_priors([np.full(3, 1 / 3), np.full(5, 0.2)]),
            backbone, make_optimizer(1e-3, 1e-3, 100, warmup, 1.0, mu_dtype=mu_dtype))


@pytest.mark.parametrize("gt_prob, dropout", [(0.5, 0.0), (1.0, 0.2)])
def test_fused_backbones_give_the_same_step_as_separate_models(gt_prob, dropout):
    """The GPU step (both backbones vmapped, stored paired and packed) is the CPU step's
    computation: loss, gradients and dropout masks.  Its conditioning pre-pass runs in inference
    mode, so with predicted-stage rows the two agree exactly only without dropout."""
    batch = make_batch()
    args = _args(dict(BACKBONE, dropout=dropout))
    plain = SARMLearner.create(*args, head_dim=16, gt_stage_prob=gt_prob)
    fused = SARMLearner.create(*args, head_dim=16, gt_stage_prob=gt_prob, fused=True)
    assert fused.fused and not plain.fused and plain.param_tree() is plain.params
    rng = jax.random.PRNGKey(3)
    # Jitted: run op by op, the backward pass alone compiles some 500 small programs, more
    # compile time than the two whole gradients.
    grad_plain = jax.jit(jax.value_and_grad(plain.loss, has_aux=True))
    grad_fused = jax.jit(jax.value_and_grad(fused.loss, has_aux=True))
    (l1, i1), g1 = grad_plain(plain.params, batch, rng)
    (l2, i2), g2 = grad_fused(fused.params, batch, rng)
    assert float(l1) > 0 and float(l1) == pytest.approx(float(l2), rel=1e-5)
    assert float(i1["stage_accuracy"]) == float(i2["stage_accuracy"])
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6), g1, fused.param_tree(g2))
    if dropout:  # dropout is live: another key gives another loss
        assert float(grad_fused(fused.params, batch, jax.random.PRNGKey(9))[0][0]) != pytest.approx(float(l2), rel=1e-6)
    # The fused step is only used for training; prediction is the sequential inference path.
    np.testing.assert_array_equal(np.asarray(plain.predict(batch)["progress"]),
                                  np.asarray(fused.predict(batch)["progress"]))
    if dropout:
        return  # the update path is the same code with or without dropout: compiled once, below
    step = jax.jit(lambda l, b: l.update(b))
    for _ in range(2):
        plain, i1 = step(plain, batch)
        fused, i2 = step(fused, batch)
    assert float(i1["grad_norm"]) == pytest.approx(float(i2["grad_norm"]), rel=1e-5)
    # Adam's normalisation turns float noise in near-zero gradient entries into parameter
    # differences of a fraction of the lr (1e-3), as in the 2-device test.
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-4), plain.params, fused.param_tree())


def test_predicted_stage_conditions_a_fixed_count_of_rows():
    """Exactly round((1 - p) * B) rows see the predicted stage, a new choice of rows per key."""
    plain = SARMLearner.create(*_args(), head_dim=16, gt_stage_prob=0.5)
    counts = {int(plain._uses_prediction(8, jax.random.PRNGKey(k)).sum()) for k in range(5)}
    assert counts == {4}
    rows = {tuple(np.sort(np.asarray(plain._prediction_rows(8, jax.random.PRNGKey(k))))) for k in range(5)}
    assert len(rows) > 1


def test_paired_layout_stores_both_backbones_stacked():
    """The fused learner keeps each backbone tensor of the two models as one [2, ...] block, reads
    back as the ordinary per-model tree, and converts to and from the per-tensor checkpoint
    layout; mismatched trees are refused."""
    from sarm_jax.models.param_storage import PairedLayout, as_layout, as_tree_layout
    fused = SARMLearner.create(*_args(), head_dim=16, fused=True)
    tree = SARMLearner.create(*_args(), head_dim=16)
    assert isinstance(fused.layout, PairedLayout)
    jax.tree.map(np.testing.assert_array_equal, fused.param_tree(), tree.params)
    rest, pair = fused.layout.unravel_pair(fused.params)
    assert "backbone" not in rest["stage"] and "stage_embed" in rest["subtask"]
    q = pair["block0"]["qkv"]["kernel"]
    assert q.shape[0] == 2
    np.testing.assert_array_equal(q[1], tree.params["subtask"]["backbone"]["block0"]["qkv"]["kernel"])
    # Every tensor of this tiny model is small: all in the packed vector.
    assert fused.params["large"] == () and fused.params["small"].size == count_params(tree.params)
    jax.tree.map(np.testing.assert_array_equal, fused.layout.ravel(tree.params), fused.params)
    fused, _ = jax.jit(lambda l, b: l.update(b))(fused, make_batch())
    per_tensor = as_tree_layout(fused)
    assert per_tensor.layout is None
    assert jax.tree.structure(per_tensor.opt_state[1][0].mu) == jax.tree.structure(tree.params)
    back = as_layout(per_tensor, fused.layout)
    jax.tree.map(np.testing.assert_array_equal, back.opt_state, fused.opt_state)
    with pytest.raises(ValueError, match="does not match the paired layout"):
        fused.layout.ravel(tree.params["stage"])
    with pytest.raises(ValueError, match="differ in structure"):
        PairedLayout.of({"a": {"k": {"x": np.ones(2)}}, "b": {"k": {"y": np.ones(2)}}}, ("a", "b"), "k")


def test_packed_layout_keeps_large_tensors_and_packs_the_rest():
    """Tensors at or above the threshold stay as they are, in tree order; the others share one
    vector; round trips are exact, optimizer-state leaves are recognised by stored structure, and
    mismatched inputs are refused with the layout's expectation."""
    from sarm_jax.models.param_storage import PackedLayout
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
    # jit-able both ways (the training step unravels inside jit and the gradient comes back packed).
    g = jax.jit(jax.grad(lambda s: sum(jnp.sum(x ** 2) for x in jax.tree.leaves(layout.unravel(s)))))(stored)
    assert layout.is_stored(g)
    np.testing.assert_array_equal(g["small"], 2 * stored["small"])


def test_bfloat16_first_moment_converts_to_the_checkpoint_layout():
    """A bf16 Adam first moment (the GPU optimizer) is still recognised as stored parameters:
    the per-tensor (checkpoint) form keeps its dtype, and converting back restores the state."""
    from sarm_jax.models.param_storage import as_layout, as_tree_layout
    learner = SARMLearner.create(*_args(mu_dtype=jnp.bfloat16), head_dim=16, fused=True)
    learner, _ = jax.jit(lambda l, b: l.update(b))(learner, make_batch())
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


def test_predict_heads_equals_predict_under_each_protocol(learner):
    batch = make_batch()
    both = np.asarray(learner.predict_heads(batch))
    assert both.shape == (len(NUM_STAGES),) + batch["mask"].shape
    for p in range(len(NUM_STAGES)):
        one = learner.predict(dict(batch, protocol=np.full_like(batch["protocol"], p)))["progress"]
        np.testing.assert_allclose(both[p], np.asarray(one), atol=1e-6)
    assert not np.allclose(both[0], both[1])  # the heads differ, so the check above can fail


def test_large_in_casts_only_the_large_tensors():
    """The gradient view: a packed layout's per-tensor matrices in the new dtype, the packed
    vector as stored; no dtype, no change; a compute copy needs packed parameters."""
    from sarm_jax.models.param_storage import PackedLayout, compute_copy, large_in
    tree = {"a": np.ones((3, 4), np.float32), "b": np.ones(3, np.float32)}
    layout = PackedLayout.of(tree, threshold=10)
    stored = layout.ravel(tree)
    view = large_in(stored, layout, jnp.bfloat16)
    assert [x.dtype for x in view["large"]] == [jnp.bfloat16] and view["small"].dtype == jnp.float32
    assert large_in(stored, layout, None) is stored
    assert compute_copy(stored, layout, None) is None
    with pytest.raises(ValueError, match="needs packed parameters"):
        compute_copy(tree, None, jnp.bfloat16)


BF16 = dict(BACKBONE, dtype=jnp.bfloat16)


@pytest.fixture
def small_large_tensors(monkeypatch):
    """Tensors of 1,024 elements or more count as large: the tiny backbone's matrices do."""
    from sarm_jax.models import param_storage
    monkeypatch.setattr(param_storage, "PACK_BELOW", 1024)


def test_bfloat16_gradients_of_the_large_tensors_train_the_float32_parameters(small_large_tensors):
    """A fused bf16 learner differentiates at its bf16 matrices: those gradients come back in
    bfloat16 and match the float32 ones; parameters and moments stay float32, and training
    follows the float32-gradient run's."""
    from sarm_jax.models.param_storage import large_in
    batch = make_batch()
    half = SARMLearner.create(*_args(BF16, warmup=1), head_dim=16, fused=True)
    assert half.grad_dtype == jnp.bfloat16 and len(half.params["large"]) >= 2  # the paired qkv and MLP matrices
    ref = half.replace(grad_dtype=None, compute_copy=None)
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
    # The same training to bf16 rounding of the gradients, which Adam's normalisation turns into
    # parameter differences of at most a few learning rates (1e-3) in near-zero entries.
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=3e-3), half.params, ref.params)


def test_kept_compute_copy_is_the_cast_of_the_parameters_and_is_made_again_on_restore(small_large_tensors):
    """The bf16 matrices carried between steps are always the cast of the float32 ones; the
    checkpoint form drops the copy and converting back makes it again."""
    from sarm_jax.models.param_storage import as_layout, as_tree_layout
    kept = SARMLearner.create(*_args(dict(BF16, dropout=0.1), warmup=1), head_dim=16, fused=True)
    assert len(kept.compute_copy) == len(kept.params["large"])
    step = jax.jit(lambda l, b: l.update(b))
    for _ in range(2):
        kept, _ = step(kept, make_batch())
    for c, p in zip(kept.compute_copy, kept.params["large"]):
        assert c.dtype == jnp.bfloat16
        np.testing.assert_array_equal(np.asarray(c, np.float32), np.asarray(p.astype(jnp.bfloat16), np.float32))
    saved = as_tree_layout(kept)
    assert saved.compute_copy is None and saved.layout is None
    back = as_layout(saved, kept.layout)
    jax.tree.map(np.testing.assert_array_equal, back.compute_copy, kept.compute_copy)
