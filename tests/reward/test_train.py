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
from sarm_jax.reward.train import TrainingError, prepare_datasets, train_and_evaluate

pytestmark = pytest.mark.compile_bound

REPO = Path(__file__).resolve().parents[2]


def tiny_config(data_dir: Path, variant: str = "smoke,state", **train):
    c = configlib.load_config(str(REPO / "configs/synthetic_sarm.py") + f":{variant}")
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


def _gpu_path(monkeypatch, on: bool):
    """Learners created from now on take the GPU path (fused, packed) or the CPU path."""
    from sarm_jax.reward import model
    monkeypatch.setattr(model, "on_gpu", lambda: on)


def test_checkpoints_are_per_tensor_whichever_path_trained(data_dir, tmp_path, monkeypatch):
    """A run trained on the GPU path (fused backbones, packed storage) writes a per-tensor
    checkpoint that the CPU path resumes, and ends where an all-CPU-path run ends."""
    train_and_evaluate(tiny_config(data_dir, max_steps=6, checkpoint_every_steps=3), str(tmp_path / "full"))
    _gpu_path(monkeypatch, True)
    train_and_evaluate(tiny_config(data_dir, max_steps=6, checkpoint_every_steps=3, halt_after_steps=3),
                       str(tmp_path / "cut"))
    step, saved = params_of(tmp_path / "cut")
    assert step == 3 and set(saved["params"]) == {"stage", "subtask"}
    assert all(np.ndim(x) > 0 for x in jax.tree.leaves(saved["opt_state"]) if np.size(x) > 1)
    _gpu_path(monkeypatch, False)
    train_and_evaluate(tiny_config(data_dir, max_steps=6, checkpoint_every_steps=3), str(tmp_path / "cut"))
    (_, a), (_, b) = params_of(tmp_path / "full"), params_of(tmp_path / "cut")
    assert jax.tree.structure(a) == jax.tree.structure(b)
    # Same arithmetic up to float summation order, which Adam's normalisation amplifies in
    # near-zero gradient entries to a fraction of the learning rate.
    for x, y in zip(jax.tree.leaves(a["params"]), jax.tree.leaves(b["params"])):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=3e-4)


def test_checkpoint_of_another_format_is_refused(data_dir, tmp_path):
    from sarm_jax.reward.model import CHECKPOINT_FORMAT, RewardModel
    # The other tests' 6-step schedule (one compiled update for all), halted at the checkpoint.
    train_and_evaluate(tiny_config(data_dir, max_steps=6, checkpoint_every_steps=2, halt_after_steps=2), str(tmp_path))
    meta_path = tmp_path / "checkpoints/model_metadata.json"
    meta = json.loads(meta_path.read_text())
    assert meta["format"] == CHECKPOINT_FORMAT == 3
    meta["format"] = 2  # bidirectional attention over slots
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(configlib.ConfigError, match=r"checkpoint format 2, but this version reads format 3 only "
                                                    r"\(format 3: slot-causal .*format 2: bidirectional attention"):
        RewardModel.from_checkpoint(tmp_path)
    del meta["format"]  # written before the field: format 2 with query-only biases, else format 1
    for biases, found in (("q", 2), ("qkv", 1)):
        meta["config"]["model"]["attention_biases"] = biases
        meta_path.write_text(json.dumps(meta))
        with pytest.raises(configlib.ConfigError, match=rf"checkpoint format {found}, but this version reads format 3"):
            RewardModel.from_checkpoint(tmp_path)
    del meta["config"]["model"]["attention_biases"]
    meta["format"] = 3
    meta_path.write_text(json.dumps(meta))
    model, learner = RewardModel.from_checkpoint(tmp_path)
    assert int(learner.step) == 2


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
    from sarm_jax.reward.data import load_reward_data
    from sarm_jax.reward.model import RewardModel
    from sarm_jax.reward.predict import curves

    # The other tests' 6-step schedule (one compiled update for all), halted at the checkpoint.
    c = tiny_config(data_dir, max_steps=6, checkpoint_every_steps=4, halt_after_steps=4)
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
    c.eval.batch_size = 16
    y, y_sparse = curves(c, model, learner, data, [ep, ep], [1, 0])
    np.testing.assert_allclose(z["progress_dense"][z["offsets"][i]:z["offsets"][i + 1]], y, atol=1e-5)
    np.testing.assert_allclose(z["progress_sparse"][z["offsets"][i]:z["offsets"][i + 1]], y_sparse, atol=1e-5)
    assert not np.allclose(y, y_sparse)
    np.testing.assert_allclose(z["progress_dense_smoothed"], smooth_progress(z["progress_dense"], z["offsets"], 5),
                               atol=1e-6)
    assert json.loads((tmp_path / "labels/sarm.json").read_text())["frames"] == n
    # All episodes' frames in one stream of batches give each episode's curve alone.
    eps, heads = data.holdout[:3], [1, 0, 1][: len(data.holdout[:3])]
    got = curves(c, model, learner, data, eps, heads)
    assert [len(g) for g in got] == [e.num_frames for e in eps]
    for e, h, g in zip(eps, heads, got):
        np.testing.assert_allclose(g, curves(c, model, learner, data, [e], [h])[0], atol=1e-6)


def test_smoothing_stays_inside_episodes():
    from sarm_jax.reward.labelling import smooth_progress

    y = np.array([0, 0, 0, 1, 1, 1], np.float32)
    out = smooth_progress(y, np.array([0, 3, 6]), 3)
    np.testing.assert_allclose(out, [0, 0, 0, 1, 1, 1])
    out = smooth_progress(np.arange(4, dtype=np.float32), np.array([0, 4]), 3)
    np.testing.assert_allclose(out, [0.5, 1, 2, 2.5])


def test_compute_dtype_and_backbone_config():
    from sarm_jax.configlib import ConfigError
    from sarm_jax.models.precision import compute_dtype
    from sarm_jax.reward.model import backbone_config
    assert compute_dtype("auto") == (jax.numpy.bfloat16 if jax.default_backend() == "gpu" else jax.numpy.float32)
    assert compute_dtype("bfloat16") == jax.numpy.bfloat16
    with pytest.raises(ConfigError, match="model.dtype must be 'auto', 'float32' or 'bfloat16', got 'fp8'"):
        compute_dtype("fp8")
    c = configlib.load_config(str(REPO / "configs/tshirt_sarm.py"))
    assert backbone_config(c, 0) == dict(d_model=768, num_layers=8, num_heads=12, mlp_dim=3072, dropout=0.1,
                                         encoder="clip", use_joint_state=True, text_vocab=0, dtype=compute_dtype("auto"))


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
    """The GPU step (fused, packed, bf16 compute: the matrices' bf16 cast kept between steps, a
    bf16 first moment) resumes from its checkpoint, which holds no copy, to the uninterrupted
    run's parameters."""
    from sarm_jax.reward.sarm_learner import SARMLearner
    created = []
    create = SARMLearner.create.__func__
    monkeypatch.setattr(SARMLearner, "create", classmethod(lambda cls, *a, **k: created.append(create(cls, *a, **k))
                                                           or created[-1]))

    def config(**train):
        c = tiny_config(data_dir, max_steps=4, checkpoint_every_steps=2, **train)
        c.model.dtype = "bfloat16"
        return c
    _gpu_path(monkeypatch, True)
    from sarm_jax.models import param_storage
    monkeypatch.setattr(param_storage, "PACK_BELOW", 1024)  # the tiny model's matrices count as large
    train_and_evaluate(config(), str(tmp_path / "full"))
    assert created and created[0].fused and created[0].grad_dtype == np.dtype(jax.numpy.bfloat16)
    assert len(created[0].compute_copy) >= 2 and all(x.dtype == jax.numpy.bfloat16 for x in created[0].compute_copy)
    # The first moment in bf16 (as the model computes), the second in float32.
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
    big = [x for x in jax.tree.leaves(a["params"]) if np.size(x) >= 1024]
    assert big and all(np.asarray(x).dtype == np.float32 for x in big)
    for x, y in zip(jax.tree.leaves(a["params"]), jax.tree.leaves(b["params"])):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_logged_throughput_counts_the_steps_of_each_interval(data_dir, tmp_path, monkeypatch):
    """samples_per_s: the samples of the steps since the last log or save over their time, from
    the end of the first dispatch on (its compilation is in no interval).  A fake clock advances
    1 s per batch placement; intervals of 1, 2 and 1 steps."""
    from sarm_jax import loop, parallel

    clock = [0.0]
    place = parallel.shard_batch

    def placed(batch, mesh, *axis):
        clock[0] += 1.0
        return place(batch, mesh, *axis)
    monkeypatch.setattr(parallel, "shard_batch", placed)
    monkeypatch.setattr(loop, "time", types.SimpleNamespace(time=lambda: clock[0]))
    c = tiny_config(data_dir, max_steps=5, checkpoint_every_steps=4, log_every_steps=2, eval_every_steps=2)
    train_and_evaluate(c, str(tmp_path))
    history = json.loads((tmp_path / "train_history.json").read_text())
    assert [h["step"] for h in history] == [2, 4, 5]
    b = c.train.batch_size
    # steps 2 (timed from 1), 3-4, 5 (after the save at 4): one second a step
    assert [h.get("samples_per_s") for h in history] == [b, b, b]


def test_non_finite_loss_without_a_checkpoint_says_so(data_dir, tmp_path):
    c = tiny_config(data_dir, max_steps=6, checkpoint_every_steps=100, log_every_steps=1, learning_rate=math.inf)
    with pytest.raises(TrainingError, match=r"stopped\. No checkpoint was written yet\."):
        train_and_evaluate(c, str(tmp_path))
    assert not list((tmp_path / "checkpoints").glob("[0-9]*"))


def test_an_ema_run_resumes_to_the_uninterrupted_result_and_is_served_from_its_checkpoint(data_dir, tmp_path):
    from sarm_jax.configlib import ConfigError
    from sarm_jax.reward.compat import check_workdir
    from sarm_jax.reward.model import RewardModel
    from sarm_jax.reward.sarm_learner import inference_params

    def config(decay=0.9, **train):
        c = tiny_config(data_dir, max_steps=6, checkpoint_every_steps=3, **train)
        c.model.ema_decay = decay
        return c

    full = train_and_evaluate(config(), str(tmp_path / "full"))
    train_and_evaluate(config(halt_after_steps=3), str(tmp_path / "cut"))
    with pytest.raises(ConfigError, match="model.ema_decay"):
        check_workdir(config(decay=0.5), str(tmp_path / "cut"))
    resumed = train_and_evaluate(config(), str(tmp_path / "cut"))
    (_, a), (_, b) = params_of(tmp_path / "full"), params_of(tmp_path / "cut")
    assert "ema_params" in a and jax.tree.structure(a["ema_params"]) == jax.tree.structure(a["params"])
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert resumed["demo_mse"] == pytest.approx(full["demo_mse"], rel=1e-6)
    _, learner = RewardModel.from_checkpoint(tmp_path / "full")
    assert learner.ema_decay == 0.9 and inference_params(learner) is learner.ema_params
    for x, y in zip(jax.tree.leaves(learner.ema_params), jax.tree.leaves(a["ema_params"])):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
