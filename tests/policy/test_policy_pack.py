"""Policy runs trained together (`train_and_evaluate_many`): BC and RA-BC runs of two seeds
packed into one vmapped step end as the runs alone do, and a pack of unlike runs is refused."""

import io
import json

import jax
import ml_collections
import numpy as np
import pytest
from policy_helpers import tiny_config

from sarm_jax.checkpoints import Checkpointer
from sarm_jax.configlib import ConfigError
from sarm_jax.data import digests
from sarm_jax.data.episode import Episode
from sarm_jax.data.frame_store import dataset_fingerprint
from sarm_jax.data.rlds import EpisodeDataset, write_dataset
from sarm_jax.policy.learner import PolicyLearner
from sarm_jax.policy.train import train_and_evaluate, train_and_evaluate_many

LENGTHS = (9, 14, 11, 20, 7)


def _episode(e: int, t: int) -> Episode:
    rng = np.random.default_rng(e)
    return Episode(
        episode_id=f"ep{e}", task="lift", fps=30.0, images={"top": np.zeros((t, 2, 2, 3), np.uint8)},
        joint_state=rng.normal(size=(t, 2)), action=rng.uniform(-1, 1, (t, 2)),
        tags={"success": "true" if e % 2 == 0 else "false"}, extras={"environment_state": rng.normal(size=(t, 1))})


def _labels(path, name: str, key: str, seed: int):
    """A label file as whole-dataset labelling writes it, of uneven per-frame progress."""
    rng = np.random.default_rng(seed)
    ids = [f"ep{e}" for e in range(len(LENGTHS))]
    progress = [np.cumsum(rng.normal(0.05, 0.1, t)).astype(np.float32) for t in LENGTHS]
    buf = io.BytesIO()
    np.savez(buf, episode_ids=np.array(ids), offsets=np.concatenate([[0], np.cumsum(LENGTHS)]),
             **{key: np.concatenate(progress)})
    out = path / "progress"
    out.mkdir(exist_ok=True)
    (out / f"{name}.npz").write_bytes(buf.getvalue())
    (out / f"{name}.json").write_text(json.dumps({
        "files": {f"{name}.npz": digests.bytes_record(buf.getvalue())},
        "dataset_fingerprint": dataset_fingerprint(EpisodeDataset.open(path, quiet=True))}))
    return out / f"{name}.npz"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    path = write_dataset([_episode(e, t) for e, t in enumerate(LENGTHS)], tmp_path_factory.mktemp("pack") / "ds",
                         name="toy")
    return path, _labels(path, "sarm", "progress_sparse", 1), _labels(path, "rewind", "progress", 2)


def run_config(path, mode="bc", seed=0, labels=None, label_key="progress_sparse"):
    c = tiny_config(mode=mode)
    c.seed = seed
    c.task = "cube_lift"
    c.env = ml_collections.ConfigDict()
    c.data = ml_collections.ConfigDict({"path": str(path), "subset": "", "labels": str(labels or ""),
                                        "label_key": label_key})
    c.eval = ml_collections.ConfigDict({"worlds": 0, "seed": 0, "at_steps": ()})
    c.train.update(batch_size=8, num_steps=4, log_every_steps=1, checkpoint_every_steps=2, progress=False)
    return c


def _final(config, workdir, obs_dim=3, action_dim=2):
    template = PolicyLearner.create(jax.random.key(0), config, obs_dim, action_dim,
                                    {"obs": (-np.ones(obs_dim), np.ones(obs_dim)),
                                     "action": (-np.ones(action_dim), np.ones(action_dim))}, kappa=1.0)
    ckpt = Checkpointer(workdir / "checkpoints")
    try:
        return ckpt.restore(template)
    finally:
        ckpt.close()


def test_runs_trained_together_equal_runs_alone(data, tmp_path):
    """BC and RA-BC (two label files) of seeds 0 and 1 in one pack: each run's parameters, EMA,
    Welford statistics and logged metrics equal the run alone's (float tolerance), each in its
    own workdir, and the BC runs keep their own form (weight 1, no statistics)."""
    path, sarm, rewind = data
    configs = [run_config(path, "bc", 0), run_config(path, "rabc", 0, sarm),
               run_config(path, "rabc", 1, rewind, "progress"), run_config(path, "bc", 1)]
    packed = train_and_evaluate_many(configs, [tmp_path / f"packed{k}" for k in range(4)])
    for k, c in enumerate(configs):
        alone = train_and_evaluate(c, str(tmp_path / f"alone{k}"))
        assert packed[k]["steps"] == alone["steps"] == 4
        for key in ("loss", "bc_loss", "weight_mean", "rabc_mu", "rabc_sigma", "rabc_count", "grad_norm", "kappa"):
            np.testing.assert_allclose(packed[k][key], alone[key], rtol=1e-5, atol=1e-7, err_msg=f"run {k}: {key}")
        hp = json.loads((tmp_path / f"packed{k}" / "train_history.json").read_text())
        ha = json.loads((tmp_path / f"alone{k}" / "train_history.json").read_text())
        assert [h["step"] for h in hp] == [h["step"] for h in ha] == [1, 2, 3, 4]
        np.testing.assert_allclose([h["loss"] for h in hp], [h["loss"] for h in ha], rtol=1e-5)
        p, a = _final(c, tmp_path / f"packed{k}"), _final(c, tmp_path / f"alone{k}")
        assert int(p.step) == int(a.step) == 4
        for x, y in zip(jax.tree.leaves(p.welford), jax.tree.leaves(a.welford)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, err_msg=f"run {k}")
        for x, y in zip(jax.tree.leaves(p.opt_state), jax.tree.leaves(a.opt_state)):  # near-cancelling sums
            y = np.asarray(y)
            np.testing.assert_allclose(np.asarray(x), y, rtol=1e-4, atol=1e-3 * np.abs(y).max(), err_msg=f"run {k}")
        # Adam's normalisation turns reduction-order noise in near-zero gradient entries into
        # parameter differences of a fraction of the learning rate (1e-3).
        diff = max(float(np.abs(np.asarray(x) - np.asarray(y)).max())
                   for x, y in zip(jax.tree.leaves((p.params, p.ema_params)), jax.tree.leaves((a.params, a.ema_params))))
        assert diff < 2e-4, (k, diff)
        assert (float(p.kappa), bool(p.frozen_stats)) == (float(a.kappa), bool(a.frozen_stats))
    assert packed[0]["weight_mean"] == packed[3]["weight_mean"] == 1.0
    assert packed[0]["rabc_count"] == 0 and packed[1]["rabc_count"] == packed[2]["rabc_count"] == 32
    assert 0 < packed[1]["weight_mean"] < 1 and packed[1]["rabc_mu"] != packed[2]["rabc_mu"]
    assert float(_final(configs[0], tmp_path / "packed0").kappa) == 1.0  # BC's own form is checkpointed
    # Runs of one seed start from the same parameters and draw the same batch and noise, so their
    # first unweighted losses agree; the other seed's differ.
    first = [json.loads((tmp_path / f"packed{k}" / "train_history.json").read_text())[0]["bc_loss"] for k in range(4)]
    assert first[0] == pytest.approx(first[1], rel=1e-6) and first[2] == pytest.approx(first[3], rel=1e-6)
    assert abs(first[0] - first[3]) > 1e-3


def test_a_pack_refuses_runs_that_differ_beyond_seed_and_weighting(data, tmp_path):
    path, sarm, _ = data
    a, b = run_config(path, "bc", 0), run_config(path, "rabc", 1, sarm)
    b.model.unet.down_dims = (8, 16)
    b.train.learning_rate = 3e-4
    with pytest.raises(ConfigError, match=r"^policy runs trained together may differ only in seed, mode, data\.labels, "
                                          r"data\.label_key; these differ: model\.unet\.down_dims, "
                                          r"train\.learning_rate$"):
        train_and_evaluate_many([a, b], [tmp_path / "a", tmp_path / "b"])
    b = run_config(path, "bc", 1)
    b.data.subset = "fastest_successful:0.5"  # another subset is other data, not another weighting
    with pytest.raises(ConfigError, match=r"these differ: data\.subset$"):
        train_and_evaluate_many([a, b], [tmp_path / "a", tmp_path / "b"])
    with pytest.raises(ConfigError, match=r"must be distinct runs in distinct workdirs, got \[\(0, 'bc'\), \(0, 'bc'\)\]"):
        train_and_evaluate_many([a, run_config(path, "bc", 0)], [tmp_path / "a", tmp_path / "b"])
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_table3_packs_all_data_runs_apart_from_the_filtered_subset(tmp_path, monkeypatch):
    """Table 3's policy runs of one task form two packs: BC on all data and both RA-BC methods
    x seeds over the all-data stream, and the filtered subset's seeds, which are other data."""
    from configs.table3 import task_stages
    from sarm_jax import launcher
    from sarm_jax.jobs import table3
    from sarm_jax.policy.train import check_pack

    stages = task_stages("cube_lift", (0, 1), smoke=True)
    progress = tmp_path / "data" / stages.data.sets[0].name / "progress"
    progress.mkdir(parents=True)
    for kind in ("rewind", "sarm"):
        (progress / f"{kind}.npz").write_bytes(b"")
    calls = []
    monkeypatch.setattr(launcher, "run_jobs_together", lambda cs, ws, ns: calls.append((list(ns), cs, ws)))
    table3.train_policies(table3.policy_runs(stages, "cube_lift", tmp_path))
    assert [names for names, _, _ in calls] == [[f"cube_lift/{n}" for n in names] for names in (
        ["BC_all/seed0", "BC_all/seed1", "RABC_ReWiND/seed0", "RABC_ReWiND/seed1", "RABC_SARM/seed0",
         "RABC_SARM/seed1"],
        ["BC_filtered/seed0", "BC_filtered/seed1"])]
    for _, configs, workdirs in calls:
        check_pack(configs, workdirs)
        assert {c.packed_job for c in configs} == {"sarm_jax.policy.train:train_and_evaluate_many"}
