"""In-loop SARM progress (sarm_jax/rl/inloop_reward.py) and the env_state encoder it scores with.

One tiny env_state SARM (`configs/sim_sarm.py:smoke,state`) is trained a few steps on a smoke sim
set cut to its least: 2 MJX cube-lift episodes at 8 px, annotated under both protocols, so the
model has both heads.  Its in-loop progress, fed the recorded frames one at a time, must equal
whole-dataset labelling of the same frames.
"""

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from sarm_jax import configlib
from sarm_jax.checkpoints import Checkpointer
from sarm_jax.configlib import ConfigError
from sarm_jax.data.episode import Episode
from sarm_jax.data.progress import read_progress
from sarm_jax.data.rlds import EpisodeDataset, write_dataset
from sarm_jax.data.sampling import WindowSampler, WindowSpec
from sarm_jax.reward.train import prepare_datasets
from sarm_jax.policy.observations import low_dim_episode
from sarm_jax.reward.data import WindowInputs, load_reward_data
from sarm_jax.reward.labelling import label_dataset
from sarm_jax.reward.model import RewardModel
from sarm_jax.rl.inloop_reward import load_inloop_reward, make_inloop_reward

pytestmark = pytest.mark.compile_bound

REPO = Path(__file__).resolve().parents[2]
JOINT_DIM = 14  # cube-lift's joint-state size
STEPS, BATCH = 4, 8


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """(config with its dataset's path set, workdir, a training batch, the losses, the learner)
    of an env_state SARM trained STEPS steps by the training job's pieces and checkpointed as
    the job checkpoints (`reward.train.train_and_evaluate`)."""
    workdir = tmp_path_factory.mktemp("inloop_sarm")
    c = configlib.load_config(str(REPO / "configs/sim_sarm.py") + ":smoke,state")
    demos = c.data.datasets.sparse.to_dict()
    demos["protocol"] = ""  # both heads from one set
    demos["generate"].update(episodes=2, annotate=2, resolution=8, protocols=("sparse", "dense"))
    c.data.datasets = ml_collections.ConfigDict({"demos": demos})
    c.eval.rollouts.generator = ""
    c = prepare_datasets(c, workdir)
    data = load_reward_data(c)
    spec = WindowSpec.from_config(c.window)
    sampler = WindowSampler(data.train, spec, seed=c.seed, protocols=data.protocol_names)
    model = RewardModel(c, data.protocols, data.proportions, sampler.texts, spec)
    inputs_fn = WindowInputs(data, data.train, sampler.texts, c.encoder.kind)
    batch = inputs_fn(sampler.sample(0, BATCH))
    # Created under jit: one compile instead of one per initializer op (the job creates eagerly).
    learner = jax.jit(model.create_learner, static_argnums=1)(batch, STEPS)
    update = jax.jit(lambda l, b: l.update(b))
    losses = []
    for step in range(STEPS):
        learner, info = update(learner, inputs_fn(sampler.sample(step, BATCH)))
        losses.append(float(info["loss"]))
    ckpt = Checkpointer(workdir / "checkpoints")
    ckpt.save_metadata(model.metadata(batch, STEPS))
    ckpt.save(STEPS, jax.device_get(learner))
    ckpt.close()
    return c, workdir, batch, losses, learner


def recorded(path):
    """The low-dimensional frames [T, D] of every episode of a dataset, in its order."""
    ds = EpisodeDataset.open(path, quiet=True)
    return [low_dim_episode(ds.episode(i).joint_state, ds.episode(i).extras) for i in range(len(ds))]


def run_stream(reward, frames, first):
    """reward_step over frames [T, B, D] and flags [T, B] in one jitted scan -> progress [T, B]."""
    reward_init, reward_step = reward

    @jax.jit
    def run(frames, first):
        return jax.lax.scan(lambda s, x: reward_step(s, *x), reward_init(frames.shape[1]), (frames, first))[1]

    return np.asarray(run(jnp.asarray(frames), jnp.asarray(first)))


def test_env_state_sarm_trains_on_the_smoke_sim_set_with_the_right_batches(trained):
    c, workdir, batch, losses, learner = trained
    assert len(losses) == STEPS and np.isfinite(losses).all()
    w = WindowSpec.from_config(c.window).length
    p = EpisodeDataset.open(c.data.datasets.demos.path, quiet=True).schema.extras["environment_state"][0]
    assert p == 22  # cube-lift's privileged observation
    assert {k: (v.shape, v.dtype) for k, v in batch.items()} == {
        "state": ((BATCH, w, JOINT_DIM), np.float32), "env_state": ((BATCH, w, p), np.float32),
        "mask": ((BATCH, w), bool), "text_id": ((BATCH,), np.int32), "protocol": ((BATCH,), np.int32),
        "stage": ((BATCH, w), np.int32), "tau": ((BATCH, w), np.float32), "progress": ((BATCH, w), np.float32)}
    model, restored = RewardModel.from_checkpoint(workdir)
    assert model.protocols == ("sparse", "dense") and model.config.encoder.kind == "env_state"
    assert int(restored.step) == STEPS and "env_embed" in restored.param_tree()["stage"]["backbone"]
    jax.tree.map(np.testing.assert_array_equal, restored.params, jax.device_get(learner.params))


def back_to_back(a, b):
    """Three worlds' frames [T, 3, D] and `first` flags [T, 3] over recorded episodes a, b:
    a then b and b then a (flagged at each start), and a then b without the flag at b."""
    ta, tb = len(a), len(b)
    frames = np.stack([np.concatenate([a, b]), np.concatenate([b, a]), np.concatenate([a, b])], 1)
    first = np.zeros(frames.shape[:2], bool)
    first[0] = True
    first[ta, 0] = first[tb, 1] = True
    return frames, first


@pytest.mark.parametrize("head, gap", [("sparse", None), ("dense", 3)])
def test_inloop_progress_equals_offline_labelling_and_first_restarts_the_window(trained, tmp_path, head, gap):
    """The first two worlds of `back_to_back` equal whole-dataset labelling of each episode, so b
    after a equals b alone; the third does not (its window still holds a).  The sparse head at
    the model's own gap (1) through the workdir loader; the dense one at gap 3, where 21 frames
    of each episode have clamped, masked slots, against labelling at gap 3."""
    c, workdir = trained[:2]
    model, learner = RewardModel.from_checkpoint(workdir)
    if gap is None:
        reward = load_inloop_reward(workdir, joint_dim=JOINT_DIM)
        gap = model.spec.frame_gap
    else:
        model.spec = dataclasses.replace(model.spec, frame_gap=gap)  # the offline windows at this gap
        reward = make_inloop_reward((model, learner), joint_dim=JOINT_DIM, gap=gap, head=head)
    z = read_progress(label_dataset(model, learner, c.data.datasets.demos.path, output=tmp_path, batch_size=64))
    a, b = recorded(c.data.datasets.demos.path)
    ta, tb = len(a), len(b)
    assert min(ta, tb) > 7 * gap + 1  # the ring wraps
    off_a, off_b = np.split(z[f"progress_{head}"], [ta])
    assert np.ptp(off_a) > 0 and len(off_b) == tb  # the labels vary over the episode
    y = run_stream(reward, *back_to_back(a, b))
    np.testing.assert_allclose(y[:ta, 0], off_a, atol=1e-6)
    np.testing.assert_allclose(y[ta:, 0], off_b, atol=1e-6)
    np.testing.assert_allclose(y[:tb, 1], off_b, atol=1e-6)
    np.testing.assert_allclose(y[tb:, 1], off_a, atol=1e-6)
    np.testing.assert_allclose(y[:ta, 2], off_a, atol=1e-6)
    assert not np.allclose(y[ta:ta + 7 * gap, 2], off_b[:7 * gap], atol=1e-6)


def test_frame_and_model_checks(trained):
    c, workdir = trained[:2]
    model, learner = RewardModel.from_checkpoint(workdir)
    init, step = make_inloop_reward((model, learner), joint_dim=JOINT_DIM, gap=1)
    with pytest.raises(ValueError, match="frames of 20 values, but the reward model reads 14 joint"):
        step(init(2), jnp.zeros((2, 20)), jnp.ones(2, bool))
    with pytest.raises(ConfigError, match="joint_dim 12, but the reward model reads 14"):
        make_inloop_reward((model, learner), joint_dim=12, gap=1)
    with pytest.raises(ConfigError, match="heads \\['sparse', 'dense'\\]; asked for 'mixed'"):
        make_inloop_reward((model, learner), joint_dim=JOINT_DIM, gap=1, head="mixed")
    conv = RewardModel(configlib.load_config(str(REPO / "configs/sim_sarm.py") + ":smoke"), model.protocol_names,
                       model.proportions, model.texts, model.spec)
    with pytest.raises(ConfigError, match="encoder is 'conv', which reads rendered frames"):
        make_inloop_reward((conv, learner), joint_dim=JOINT_DIM, gap=1)


def test_a_dataset_without_environment_state_is_one_clear_error(trained, tmp_path):
    c, workdir = trained[:2]
    model, learner = RewardModel.from_checkpoint(workdir)
    t = 5

    def dataset(name, extras):
        ep = Episode(episode_id=f"{name}0", task=model.texts[0], fps=30.0,
                     images={"top": np.zeros((t, 8, 8, 3), np.uint8)}, joint_state=np.zeros((t, JOINT_DIM)),
                     action=np.zeros((t, 7)), extras=extras)
        return write_dataset([ep], tmp_path / name, name=name)

    path = dataset("plain", {})
    with pytest.raises(ConfigError) as e:
        label_dataset(model, learner, path, output=tmp_path / "labels")
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg and "episode 'plain0'" in msg
    assert "no field 'extras/environment_state', which encoder.kind 'env_state' reads (its extras: none)" in msg
    path = dataset("other", {"environment_state": np.zeros((t, 9))})
    with pytest.raises(ConfigError, match=r"episode 'other0': field 'extras/environment_state' has per-frame shape"
                                          r" \[9\], but the reward model reads \[22\]"):
        label_dataset(model, learner, path, output=tmp_path / "labels")
    rewind = configlib.load_config(str(REPO / "configs/sim_sarm.py") + ":smoke,state,rewind")
    assert (rewind.model.kind, rewind.encoder.kind) == ("rewind", "env_state")
