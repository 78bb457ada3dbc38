"""Stores held on the accelerator (`reward.device_data`) and models trained together (seeds packed)."""

import json
from pathlib import Path

import jax
import numpy as np
import pytest

from sarm_jax.configlib import ConfigError
from sarm_jax.data.sampling import WindowSampler, WindowSpec
from sarm_jax.reward.train import prepare_datasets
from sarm_jax.reward.data import WindowInputs, hold_on_device, load_reward_data
from sarm_jax.reward.train import TrainingError, train_and_evaluate, train_and_evaluate_seeds
from test_train import params_of, tiny_config

pytestmark = pytest.mark.compile_bound


def pixel_config(data_dir: Path, **train):
    """The synthetic smoke config with its conv encoder (pixels), rollouts beside the datasets."""
    c = tiny_config(data_dir, "smoke", **train)
    c.eval.rollouts.path = str(data_dir / "rollouts")
    return c


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    prepare_datasets(pixel_config(d), d)
    return d


def _batches(data, steps=3, batch=16):
    spec = WindowSpec(observation_steps=4, frame_gap=2, max_rewind=2, rewind_prob=0.8, perturb_prob=0.3)
    sampler = WindowSampler(data.train, spec, seed=3, protocols=data.protocol_names)
    return sampler, [sampler.sample(i, batch) for i in range(steps)]


def test_device_gather_equals_the_host_gather(data_dir):
    """Frames, joint state, text ids and targets of augmented windows (rewinds, perturbed texts,
    clamped slots) over two stores are the same values whether gathered on the host or from the
    device tables, also for a batch with a leading model axis."""
    c = pixel_config(data_dir)
    data = load_reward_data(c)
    sampler, batches = _batches(data)
    host = WindowInputs(data, data.train, sampler.texts, c.encoder.kind)
    assert not host.on_device
    assert hold_on_device(c, data)
    assert set(data.device.arrays) == {"sparse", "dense"}
    device = WindowInputs(data, data.train, sampler.texts, c.encoder.kind)
    assert device.on_device
    for b in batches:
        want, got = host(b), jax.device_get(device(b))
        assert set(got) == set(want) and got["frames"].dtype == np.uint8 and got["frames"].ndim == 6
        for k in want:
            np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    assert {int(e) for b in batches for e in b["episode"]} > {0}  # several episodes and both stores drawn
    stores = {data.train[int(e)].episode_id.partition("/")[0] for b in batches for e in b["episode"]}
    assert stores == {"sparse", "dense"}
    stacked = {k: np.stack([batches[0][k], batches[1][k]]) for k in batches[0]}
    both = jax.device_get(jax.jit(device.gather)(device.tables, stacked))
    np.testing.assert_array_equal(both["frames"][1], host(batches[1])["frames"])


def test_stores_over_the_budget_stay_on_the_host(data_dir):
    c = pixel_config(data_dir)
    c.data.device_memory_fraction = 1e-12
    data = load_reward_data(c)
    assert not hold_on_device(c, data)
    assert data.device.arrays == {}
    assert not WindowInputs(data, data.train, _batches(data)[0].texts, c.encoder.kind).on_device
    c.data.device_memory_fraction = 0.0
    assert not hold_on_device(c, load_reward_data(c))


def test_seeds_trained_together_equal_runs_alone(data_dir, tmp_path):
    """Two seeds packed into one vmapped step end with the parameters, logged losses and
    evaluation metrics of the two runs alone (float tolerance), each in its own workdir."""
    configs = [pixel_config(data_dir, max_steps=4, checkpoint_every_steps=2) for _ in range(2)]
    for k, c in enumerate(configs):
        c.seed = k
    packed = train_and_evaluate_seeds(configs, [tmp_path / "packed0", tmp_path / "packed1"])
    for k, c in enumerate(configs):
        alone = train_and_evaluate(c, str(tmp_path / f"alone{k}"))
        assert packed[k]["steps"] == alone["steps"] == 4
        for key in ("loss", "demo_mse", "rollout_rho"):
            assert packed[k][key] == pytest.approx(alone[key], rel=1e-4, abs=1e-6), key
        (s1, a), (s2, b) = params_of(tmp_path / f"packed{k}"), params_of(tmp_path / f"alone{k}")
        assert s1 == s2 == 4
        for x, y in zip(jax.tree.leaves(a["params"]), jax.tree.leaves(b["params"])):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-6)
        names = sorted(p.name for p in (tmp_path / f"alone{k}").iterdir())
        assert sorted(p.name for p in (tmp_path / f"packed{k}").iterdir()) == names
        hp = json.loads((tmp_path / f"packed{k}" / "train_history.json").read_text())
        ha = json.loads((tmp_path / f"alone{k}" / "train_history.json").read_text())
        assert [h["step"] for h in hp] == [h["step"] for h in ha]
        np.testing.assert_allclose([h["loss"] for h in hp], [h["loss"] for h in ha], rtol=1e-4)
    # the two seeds trained different models
    (_, a), (_, b) = params_of(tmp_path / "packed0"), params_of(tmp_path / "packed1")
    assert any(not np.allclose(x, y) for x, y in zip(jax.tree.leaves(a["params"]), jax.tree.leaves(b["params"])))


def test_a_pack_refuses_configs_that_differ_beyond_the_seed(data_dir, tmp_path):
    a, b = pixel_config(data_dir, max_steps=2), pixel_config(data_dir, max_steps=2)
    b.seed = 1
    b.model.dropout = 0.3
    with pytest.raises(ConfigError, match="differ only in seed"):
        train_and_evaluate_seeds([a, b], [tmp_path / "a", tmp_path / "b"])
    b = pixel_config(data_dir, max_steps=2)
    with pytest.raises(ConfigError, match=r"distinct seeds, got \[0, 0\]"):
        train_and_evaluate_seeds([a, b], [tmp_path / "a", tmp_path / "b"])
    assert not (tmp_path / "a").exists()


def test_a_pack_resumes_only_from_a_common_step(data_dir, tmp_path):
    a = pixel_config(data_dir, max_steps=4, checkpoint_every_steps=2, halt_after_steps=2)
    train_and_evaluate(a, str(tmp_path / "s0"))
    b = pixel_config(data_dir, max_steps=4, checkpoint_every_steps=2)
    b.seed = 1
    a = pixel_config(data_dir, max_steps=4, checkpoint_every_steps=2)
    with pytest.raises(TrainingError, match=r"resume from the same step; .*s0: step 2, .*s1: none"):
        train_and_evaluate_seeds([a, b], [tmp_path / "s0", tmp_path / "s1"])


def test_an_evaluation_set_added_again_keeps_its_store_and_a_new_one_replaces_it(data_dir, tmp_path):
    """The seeds of a pack add the same rollouts in turn: the store and its device copy are kept;
    another dataset under the same name replaces both."""
    import shutil

    from sarm_jax.reward.data import add_eval_dataset

    c = pixel_config(data_dir)
    data = load_reward_data(c)
    assert hold_on_device(c, data)
    metas = add_eval_dataset(c, data, "rollouts", data_dir / "rollouts")
    store, table = data.stores["rollouts"], data.device.arrays["rollouts"]
    again = add_eval_dataset(c, data, "rollouts", data_dir / "rollouts")
    assert again == metas and data.stores["rollouts"] is store and data.device.arrays["rollouts"] is table
    other = tmp_path / "other"
    shutil.copytree(data_dir / "dense", other)
    replaced = add_eval_dataset(c, data, "rollouts", other)
    assert [m["episode_id"].partition("/")[0] for m in replaced] == ["rollouts"] * len(replaced)
    assert data.stores["rollouts"] is not store and data.device.arrays["rollouts"] is not table
    assert data.stores["rollouts"].num_rows == sum(m["num_frames"] for m in replaced)
