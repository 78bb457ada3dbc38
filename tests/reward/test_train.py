"""The reward-model training job end to end on tiny generated datasets."""

import json
import math
import types
from pathlib import Path

import jax
import numpy as np
import pytest

from sarm_jax import configlib
from sarm_jax.checkpoints import Checkpointer
from sarm_jax.jobs.train_reward import prepare_datasets
from sarm_jax.reward.train import TrainingError, train_and_evaluate

REPO = Path(__file__).resolve().parents[2]


def tiny_config(data_dir: Path, **train):
    c = configlib.load_config(str(REPO / "configs/synthetic_sarm.py") + ":smoke,state")
    for name in ("sparse", "dense"):
        c.data.datasets[name].path = str(data_dir / name)
    c.train.progress = False
    for k, v in train.items():
        c.train[k] = v
    return c


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    prepare_datasets(tiny_config(d), d)
    return d


def params_of(workdir):
    ckpt = Checkpointer(Path(workdir) / "checkpoints")
    step = ckpt.latest_step()
    restored = ckpt._manager.restore(step)
    ckpt.close()
    return step, restored


def test_resume_gives_the_uninterrupted_result(data_dir, tmp_path):
    full = train_and_evaluate(tiny_config(data_dir, max_steps=6, checkpoint_every_steps=3), str(tmp_path / "full"))
    assert full["steps"] == 6
    cut = tiny_config(data_dir, max_steps=6, checkpoint_every_steps=3, halt_after_steps=3)
    train_and_evaluate(cut, str(tmp_path / "cut"))
    assert params_of(tmp_path / "cut")[0] == 3
    resumed = train_and_evaluate(tiny_config(data_dir, max_steps=6, checkpoint_every_steps=3), str(tmp_path / "cut"))
    assert resumed["steps"] == 6
    (s1, a), (s2, b) = params_of(tmp_path / "full"), params_of(tmp_path / "cut")
    assert s1 == s2 == 6
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert resumed["demo_mse"] == pytest.approx(full["demo_mse"], rel=1e-6)
    meta = json.loads((tmp_path / "full/checkpoints/model_metadata.json").read_text())
    assert set(meta["protocols"]) == {"sparse", "dense"} and len(meta["proportions"]["dense"]) == 5
    assert (tmp_path / "full/loss_curves.png").stat().st_size > 0


def test_checkpoints_are_per_tensor_whichever_layout_trained(data_dir, tmp_path):
    """A run trained with fused, flat parameters (the GPU default) writes a per-tensor checkpoint that
    a per-tensor run (the CPU default) resumes, and ends where an all-per-tensor run ends."""
    full = tiny_config(data_dir, max_steps=6, checkpoint_every_steps=3)
    full.model.flat_params = "false"
    train_and_evaluate(full, str(tmp_path / "full"))
    cut = tiny_config(data_dir, max_steps=6, checkpoint_every_steps=3, halt_after_steps=3)
    cut.model.flat_params = "true"
    cut.model.fuse_models = "true"  # the paired flat layout: both backbones' tensors side by side
    train_and_evaluate(cut, str(tmp_path / "cut"))
    step, saved = params_of(tmp_path / "cut")
    assert step == 3 and set(saved["params"]) == {"stage", "subtask"}
    assert all(np.ndim(x) > 0 for x in jax.tree.leaves(saved["opt_state"]) if np.size(x) > 1)
    resume = tiny_config(data_dir, max_steps=6, checkpoint_every_steps=3)
    resume.model.flat_params = "false"
    train_and_evaluate(resume, str(tmp_path / "cut"))
    (_, a), (_, b) = params_of(tmp_path / "full"), params_of(tmp_path / "cut")
    assert jax.tree.structure(a) == jax.tree.structure(b)
    # Same arithmetic up to float summation order, which Adam's normalisation amplifies in
    # near-zero gradient entries to a fraction of the learning rate.
    for x, y in zip(jax.tree.leaves(a["params"]), jax.tree.leaves(b["params"])):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=3e-4)


def test_fits_the_data_far_below_the_constant_predictor(data_dir, tmp_path):
    c = tiny_config(data_dir, max_steps=300, learning_rate=3e-3, log_every_steps=50,
                    checkpoint_every_steps=1000, eval_every_steps=1000)
    c.model.d_model, c.model.mlp_dim, c.model.head_dim = 64, 128, 64
    c.eval.mode = "own"  # each episode through its own protocol's head and priors
    metrics = train_and_evaluate(c, str(tmp_path))
    ev = json.loads((tmp_path / "holdout_eval.json").read_text())
    # Constant predictor baseline: predict the mean hold-out progress everywhere.
    from sarm_jax.reward.data import load_reward_data
    truth = np.concatenate([e.progress for e in load_reward_data(c).holdout])
    constant = float(((truth - truth.mean()) ** 2).mean())
    assert metrics["demo_mse"] < 0.2 * constant, (metrics["demo_mse"], constant)
    assert ev["mode"] == "own" and len(ev["per_episode_mse"]) == metrics["holdout_episodes"]


def test_non_finite_loss_stops_and_keeps_last_good_checkpoint(data_dir, tmp_path):
    c = tiny_config(data_dir, max_steps=6, checkpoint_every_steps=2, log_every_steps=1)
    train_and_evaluate(tiny_config(data_dir, max_steps=6, checkpoint_every_steps=2, halt_after_steps=2),
                       str(tmp_path))
    c.train.learning_rate = math.inf
    with pytest.raises(TrainingError, match=r"non-finite training loss at step [34] .*last good checkpoint \(step 2\)"):
        train_and_evaluate(c, str(tmp_path))
    assert params_of(tmp_path)[0] == 2


def test_missing_protocol_in_dataset_is_a_clear_error(data_dir, tmp_path):
    c = tiny_config(data_dir)
    c.data.datasets.sparse.protocol = "dense"
    with pytest.raises(configlib.ConfigError, match="dataset 'sparse' .* has no 'dense' annotations"):
        train_and_evaluate(c, str(tmp_path))


def test_label_every_frame_matches_the_evaluation_path(data_dir, tmp_path):
    from sarm_jax.reward.labelling import label_dataset, smooth_progress
    from sarm_jax.reward.data import WindowInputs, load_reward_data
    from sarm_jax.reward.model import RewardModel
    from sarm_jax.reward.predict import predict_episode

    c = tiny_config(data_dir, max_steps=4, checkpoint_every_steps=4)
    train_and_evaluate(c, str(tmp_path / "wd"))
    model, learner = RewardModel.from_checkpoint(tmp_path / "wd")
    assert model.protocols == ("sparse", "dense") and int(learner.step) == 4
    path = label_dataset(model, learner, data_dir / "dense", output=tmp_path / "labels", batch_size=32,
                         smoothing_window=5)
    z = np.load(path)
    n = int(z["offsets"][-1])
    assert z["progress_sparse"].shape == z["progress_dense"].shape == (n,)
    with pytest.raises(configlib.ConfigError, match="an encoder was passed, but the model's encoder is 'state'"):
        label_dataset(model, learner, data_dir / "dense", output=tmp_path / "x", encoder=object())
    assert ((z["progress_dense"] >= 0) & (z["progress_dense"] <= 1)).all()
    # The same frames through the hold-out evaluation path give the same progress.
    data = load_reward_data(c)
    ep = next(e for e in data.holdout if e.episode_id.startswith("dense/"))
    local = ep.episode_id.split("/", 1)[1]
    i = list(z["episode_ids"]).index(local)
    inputs_fn = WindowInputs(data, data.holdout, model.texts, "state")
    y = predict_episode(model, learner, inputs_fn, data.holdout.index(ep), ep.num_frames, 1,
                        jax.jit(lambda l, x: l.predict(x)["progress"]), 16)
    np.testing.assert_allclose(z["progress_dense"][z["offsets"][i]:z["offsets"][i + 1]], y, atol=1e-5)
    y_sparse = predict_episode(model, learner, inputs_fn, data.holdout.index(ep), ep.num_frames, 0,
                               jax.jit(lambda l, x: l.predict(x)["progress"]), 16)
    np.testing.assert_allclose(z["progress_sparse"][z["offsets"][i]:z["offsets"][i + 1]], y_sparse, atol=1e-5)
    assert not np.allclose(y, y_sparse)
    np.testing.assert_allclose(z["progress_dense_smoothed"], smooth_progress(z["progress_dense"], z["offsets"], 5),
                               atol=1e-6)
    assert json.loads((tmp_path / "labels/sarm.json").read_text())["frames"] == n


def test_smoothing_stays_inside_episodes():
    from sarm_jax.reward.labelling import smooth_progress

    y = np.array([0, 0, 0, 1, 1, 1], np.float32)
    out = smooth_progress(y, np.array([0, 3, 6]), 3)
    np.testing.assert_allclose(out, [0, 0, 0, 1, 1, 1])
    out = smooth_progress(np.arange(4, dtype=np.float32), np.array([0, 4]), 3)
    np.testing.assert_allclose(out, [0.5, 1, 2, 2.5])


def test_param_storage_reads_the_config_field():
    from sarm_jax.configlib import ConfigError
    from sarm_jax.reward.train import param_storage
    gpu = jax.default_backend() == "gpu"
    assert param_storage("packed", fused_sarm=False) == "packed" and param_storage("PACKED", fused_sarm=True) == "packed"
    assert param_storage("true", fused_sarm=True) is True and param_storage(False, fused_sarm=True) is False
    assert param_storage("auto", fused_sarm=True) == ("packed" if gpu else False)
    assert param_storage("auto", fused_sarm=False) is gpu
    with pytest.raises(ConfigError, match="model.flat_params must be 'auto', True, False or 'packed', got 'half'"):
        param_storage("half", fused_sarm=True)
    from sarm_jax.reward.train import adam_mu_dtype
    assert adam_mu_dtype("float32") is None and adam_mu_dtype("bfloat16") == jax.numpy.bfloat16
    assert adam_mu_dtype("bfloat16", jax.numpy.float32) == jax.numpy.bfloat16
    assert adam_mu_dtype("auto", jax.numpy.bfloat16) == jax.numpy.bfloat16
    assert adam_mu_dtype("auto", jax.numpy.float32) is None and adam_mu_dtype("float32", jax.numpy.bfloat16) is None
    with pytest.raises(ConfigError, match="train.adam_mu_dtype must be 'auto', 'float32' or 'bfloat16', got 'fp8'"):
        adam_mu_dtype("fp8")
    from sarm_jax.reward.train import gradient_dtype
    bf16 = jax.numpy.dtype(jax.numpy.bfloat16)
    assert gradient_dtype("auto", jax.numpy.float32) is None and gradient_dtype("auto", jax.numpy.bfloat16) == bf16
    assert gradient_dtype("float32", jax.numpy.bfloat16) is None and gradient_dtype("bfloat16", jax.numpy.float32) == bf16
    with pytest.raises(ConfigError, match="train.grad_dtype must be 'auto', 'float32' or 'bfloat16', got 'fp16'"):
        gradient_dtype("fp16", jax.numpy.float32)
    from sarm_jax.reward.model import backbone_config
    c = configlib.load_config(str(REPO / "configs/tshirt_sarm.py"))
    assert backbone_config(c, 0)["attention"] == "xla" and backbone_config(c, 0)["attention_keys"] == "mask"
    c.model.attention_keys = "lengths"
    assert backbone_config(c, 0)["attention_keys"] == "lengths"
    c.model.attention = "flash"
    with pytest.raises(ConfigError, match=r"model.attention must be one of \('xla', 'cudnn', 'auto'\), got 'flash'"):
        backbone_config(c, 0)
    c.model.attention = "xla"
    assert backbone_config(c, 0)["attention_biases"] == "q"  # the configs' default (session 13's H200 figures)
    del c.model["attention_biases"]  # a checkpoint's config from before the field: the biases it was trained with
    assert backbone_config(c, 0)["attention_biases"] == "qkv"
    c.model.attention_biases = "k"
    with pytest.raises(ConfigError, match=r"model.attention_biases must be one of \('qkv', 'qv', 'q'\), got 'k'"):
        backbone_config(c, 0)


def test_auto_attention_is_cudnn_only_on_cuda_gpus_in_bf16(monkeypatch):
    from types import SimpleNamespace

    from sarm_jax.reward import train
    bf16, f32 = jax.numpy.bfloat16, jax.numpy.float32
    assert train.attention_implementation("xla", bf16) == "xla" and train.attention_implementation("cudnn", f32) == "cudnn"
    assert train.attention_implementation("auto", bf16) == ("cudnn" if jax.default_backend() == "gpu" else "xla")

    def machine(backend, capability):
        monkeypatch.setattr(train.jax, "default_backend", lambda: backend)
        monkeypatch.setattr(train.jax, "devices", lambda: [SimpleNamespace(compute_capability=capability)])

    machine("gpu", "9.0")
    assert train.attention_implementation("auto", bf16) == "cudnn"
    assert train.attention_implementation("auto", f32) == "xla"  # cuDNN's fused attention takes bf16/fp16 only
    machine("gpu", "7.5")
    assert train.attention_implementation("auto", bf16) == "xla"
    machine("gpu", None)  # a GPU that reports no CUDA compute capability (ROCm)
    assert train.attention_implementation("auto", bf16) == "xla"
    machine("cpu", None)
    assert train.attention_implementation("auto", bf16) == "xla"
    c = configlib.load_config(str(REPO / "configs/tshirt_sarm.py"))
    c.model.attention, c.model.dtype = "auto", "bfloat16"
    assert train.backbone_config(c, 0)["attention"] == "xla"
    machine("gpu", "8.0")
    assert train.backbone_config(c, 0)["attention"] == "cudnn"
    c.model.dtype = "auto"  # bf16 on GPUs
    assert train.backbone_config(c, 0)["attention"] == "cudnn"


def test_labelling_during_a_cache_build_reraises_its_thread_error():
    from sarm_jax.reward.labelling import _LabelsDuringBuild

    during = _LabelsDuringBuild(None, None, (), [], np.array([0, 4]), 2, 2)  # no model: its thread fails
    view = types.SimpleNamespace(directory=None)  # what EmbeddingStore reads of a cache up front
    during.stop()  # never started: nothing to wait for
    during(view, 0)
    during.stop(raise_error=False)  # the cache build failed too: its error is the one raised
    during(view, 0)
    with pytest.raises(AttributeError, match="config"):
        during.stop()
    assert not during.labelled.any()


def test_resume_with_the_kept_bfloat16_copy_gives_the_uninterrupted_result(data_dir, tmp_path, monkeypatch):
    """The GPU step's storage (fused, packed, bf16 compute, train.grad_dtype auto: the matrices'
    bf16 cast kept between steps) resumes from its checkpoint, which holds no copy, to the
    uninterrupted run's parameters."""
    from sarm_jax.reward.sarm_learner import SARMLearner
    created = []
    create = SARMLearner.create.__func__
    monkeypatch.setattr(SARMLearner, "create", classmethod(lambda cls, *a, **k: created.append(create(cls, *a, **k))
                                                           or created[-1]))

    def config(**train):
        c = tiny_config(data_dir, max_steps=4, checkpoint_every_steps=2, **train)
        c.model.update(dict(d_model=512, num_layers=1, num_heads=8, mlp_dim=2048, dtype="bfloat16",
                            fuse_models="true", flat_params="packed"))
        return c
    train_and_evaluate(config(), str(tmp_path / "full"))
    assert created and created[0].keep_compute_copy and created[0].grad_dtype == np.dtype(jax.numpy.bfloat16)
    assert len(created[0].compute_copy) >= 2 and all(x.dtype == jax.numpy.bfloat16 for x in created[0].compute_copy)
    # train.adam_mu_dtype "auto": the first moment in bf16 (as the model computes), the second in float32.
    import optax
    adam = [s for s in jax.tree.leaves(created[0].opt_state, is_leaf=lambda x: isinstance(x, optax.ScaleByAdamState))
            if isinstance(s, optax.ScaleByAdamState)]
    assert len(adam) == 1
    assert {x.dtype for x in jax.tree.leaves(adam[0].mu)} == {np.dtype(jax.numpy.bfloat16)}
    assert {x.dtype for x in jax.tree.leaves(adam[0].nu)} == {np.dtype(np.float32)}
    train_and_evaluate(config(halt_after_steps=2), str(tmp_path / "cut"))
    train_and_evaluate(config(), str(tmp_path / "cut"))
    (s1, a), (s2, b) = params_of(tmp_path / "full"), params_of(tmp_path / "cut")
    assert s1 == s2 == 4 and a.get("compute_copy") is None
    big = [x for x in jax.tree.leaves(a["params"]) if np.size(x) >= 1 << 20]
    assert big and all(np.asarray(x).dtype == np.float32 for x in big)
    for x, y in zip(jax.tree.leaves(a["params"]), jax.tree.leaves(b["params"])):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_several_steps_per_call_give_the_single_step_result(data_dir, tmp_path):
    """train.steps_per_call scans the update over stacked batches: the same steps, keys and
    batches as one call each (a 5-step run: two groups of 2, then one step alone)."""
    def run(name, k):
        c = tiny_config(data_dir, max_steps=5, checkpoint_every_steps=2, log_every_steps=2, eval_every_steps=2,
                        steps_per_call=k)
        return train_and_evaluate(c, str(tmp_path / name))
    one, two = run("one", 1), run("two", 2)
    (s1, a), (s2, b) = params_of(tmp_path / "one"), params_of(tmp_path / "two")
    assert s1 == s2 == 5 and one["steps"] == two["steps"] == 5
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)
    assert two["loss"] == pytest.approx(one["loss"], rel=1e-5)
    logged = [h["step"] for h in json.loads((tmp_path / "two/train_history.json").read_text())]
    assert logged == [2, 4, 5]
    with pytest.raises(configlib.ConfigError, match=r"train.log_every_steps \(3\) must be a multiple of train.steps_per_call \(2\)"):
        train_and_evaluate(tiny_config(data_dir, max_steps=4, checkpoint_every_steps=2, log_every_steps=3,
                                       eval_every_steps=2, steps_per_call=2), str(tmp_path / "bad"))
    assert not (tmp_path / "bad/checkpoints").exists()


def test_logged_throughput_counts_the_steps_of_each_interval(data_dir, tmp_path, monkeypatch):
    """samples_per_s: the samples of the steps since the last log or save over their time, from
    the end of the first dispatch on (its compilation is in no interval).  A fake clock advances
    1 s per dispatch's batch placement; intervals of 1, 2 and 1 steps (one call each), and of 2 steps
    in one call (two steps per call)."""
    from sarm_jax import parallel
    from sarm_jax.reward import train as train_module

    clock = [0.0]
    place = parallel.shard_batch

    def placed(batch, mesh):
        clock[0] += 1.0
        return place(batch, mesh)
    monkeypatch.setattr(parallel, "shard_batch", placed)
    monkeypatch.setattr(train_module, "time", types.SimpleNamespace(time=lambda: clock[0]))

    def rates(name, k):
        c = tiny_config(data_dir, max_steps=5, checkpoint_every_steps=4, log_every_steps=2, eval_every_steps=2,
                        steps_per_call=k)
        train_and_evaluate(c, str(tmp_path / name))
        history = json.loads((tmp_path / name / "train_history.json").read_text())
        assert [h["step"] for h in history] == [2, 4, 5]
        return [h.get("samples_per_s") for h in history], c.train.batch_size
    (one, b), (two, _) = rates("one", 1), rates("two", 2)
    assert one == [b, b, b]  # steps 2 (timed from 1), 3-4, 5 (after the save at 4): one second a step
    assert two == [None, 2 * b, b]  # the first group ends at the first log; then 2 steps a call, then 1
