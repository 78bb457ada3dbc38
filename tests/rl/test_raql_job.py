"""The RA-QL job's pieces: a policy workdir restores into the same PolicyLearner, both arms run
on the same batches with evaluations at the expected steps and final checkpoints (with eta = 0
the RA-QL actor equals continued BC bit for bit: "eta = 0 is exactly a BC update"
through `DiffQLLearner.update` vs `PolicyLearner.update`), success
rewards come from the tags, and the config refuses what it cannot run."""

import json

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
from rl_helpers import (ACTION_DIM, HORIZON, N_ACT, N_OBS, OBS_DIM, STATS, episodes_dataset, memory_dataset,
                        tiny_policy_config, tiny_rl_config)
from scripts import run_notebook

from configs import raql
from sarm_jax.checkpoints import Checkpointer
from sarm_jax.configlib import ConfigError
from sarm_jax.rl import train as rl_train
from sarm_jax.policy.learner import PolicyLearner

pytestmark = pytest.mark.compile_bound


@pytest.fixture(scope="module")
def actor():
    return PolicyLearner.create(jax.random.PRNGKey(0), tiny_policy_config(), OBS_DIM, ACTION_DIM, STATS)


def test_load_pretrained_restores_the_checkpoint(tmp_path, actor):
    moved = actor.replace(params=jax.tree.map(lambda x: x + 1.0, actor.params), step=actor.step + 7)
    ckpt = Checkpointer(tmp_path / "checkpoints")
    ckpt.save_metadata({"kind": "diffusion_policy", "config": tiny_policy_config().to_dict(), "obs_dim": OBS_DIM,
                        "action_dim": ACTION_DIM, "kappa": None})
    ckpt.save(7, jax.device_get(moved))
    ckpt.close()
    got, pconf, meta = rl_train.load_pretrained(tmp_path)
    assert int(got.step) == 7 and pconf.policy.horizon == 8
    for a, b in zip(jax.tree.leaves(got.params), jax.tree.leaves(moved.params)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(got.normalizer.maxs["action"], STATS["action"][1])
    with pytest.raises(ConfigError) as e:
        rl_train.load_pretrained(tmp_path / "elsewhere")
    assert str(e.value) == (f"{tmp_path / 'elsewhere'}: no finished checkpoint in {tmp_path / 'elsewhere/checkpoints'};"
                            " expected the workdir of a configs/policy_sim.py run")
    assert not (tmp_path / "elsewhere").exists()


def test_finetune_runs_both_arms_and_eta_zero_is_exactly_bc(tmp_path, actor):
    data = memory_dataset([12, 10], [True, False])
    c = raql.get_config("offline")
    c.rl = tiny_rl_config(eta=0.0)
    c.data.reward = "given"
    c.train.update(batch_size=4, num_steps=4, log_every_steps=2, learning_rate=1e-3)
    c.eval.every_steps = 2
    calls = []

    def evaluate(learner, step, arm):
        calls.append((arm, step))
        assert isinstance(learner, PolicyLearner) and learner.num_inference_steps == 2
        return {"success_rate": 0.5}

    metrics, learners = rl_train.finetune(c, tmp_path, actor, rl_train.make_transitions(c, data), evaluate)
    # eta = 0: RA-QL's actor steps are exactly continued BC's (same batches, optimizer and draws).
    assert int(learners["raql"].actor.step) == int(learners["bc"].step) == 4
    for a, b in zip(jax.tree.leaves((learners["raql"].actor.params, learners["raql"].actor.opt_state)),
                    jax.tree.leaves((learners["bc"].params, learners["bc"].opt_state))):
        np.testing.assert_array_equal(a, b)
    assert calls == [(a, s) for s in (0, 2, 4) for a in ("raql", "bc")]
    assert metrics["raql/eval_success_rate"] == 0.5 and np.isfinite(metrics["raql/critic_loss"])
    assert np.isfinite(metrics["bc/loss"])
    for arm in ("raql", "bc"):
        assert Checkpointer(tmp_path / arm / "checkpoints").latest_step() == 4
    assert (tmp_path / "train_log.json").is_file()


def test_success_rewards_mark_the_step_into_a_successful_end():
    data = memory_dataset([4, 3], [True, False])
    np.testing.assert_array_equal(rl_train.success_rewards(data), [0, 0, 1, 0, 0, 0, 0])


def test_config_variants_and_refusals(tmp_path):
    c = raql.get_config("smoke")
    assert c.data.reward == "given" and c.pretrain.steps > 0 and c.eval.worlds == 0
    assert raql.get_config().rl.ema_start == 1000 and raql.get_config().train.num_steps == 10_000
    with pytest.raises(ConfigError, match="choose one of"):
        raql.get_config("offline,smoke")
    with pytest.raises(ConfigError, match="needs pretrained="):
        rl_train.train_and_evaluate(raql.get_config("offline"), str(tmp_path))
    c = raql.get_config("offline")
    c.pretrain.steps = 1
    c.policy_config = ml_collections.ConfigDict(tiny_policy_config().to_dict())
    c.data.path = str(tmp_path)
    with pytest.raises(ConfigError, match="needs data.labels"):
        rl_train.train_and_evaluate(c, str(tmp_path))


def test_finetune_refuses_a_schedule(tmp_path):
    c = raql.get_config("offline")
    c.train.lr_schedule = "cosine"
    with pytest.raises(ConfigError, match="train.lr_schedule must be 'constant' for fine-tuning"):
        rl_train.finetune(c, tmp_path, None, None)


# ---- the online arm -------------------------------------------------------------------------
def fake_collector(steps: int):
    """A collector with `make_collector`'s contract and no simulation: worlds whose episodes last
    6 frames (even ones end in success), random frames, delta rewards of the frame's first entry;
    its info reports the update count of the learner it was given."""
    from sarm_jax.rl import online

    def init(keys):
        b = keys.shape[0]
        return {"t": jnp.zeros((), jnp.int32), "keys": keys,
                "tail": online.empty_tail(b, N_OBS, N_ACT, HORIZON, OBS_DIM, ACTION_DIM)}

    def collect(state, learner):
        b = state["keys"].shape[0]
        t = state["t"] + jnp.arange(steps)
        width = OBS_DIM + ACTION_DIM
        draw = jax.vmap(lambda i: jax.random.uniform(jax.random.fold_in(jax.random.key(0), i), (b, width),
                                                     minval=-1, maxval=1))(t).swapaxes(0, 1)
        done = jnp.broadcast_to(t % 6 == 5, (b, steps))
        seg = {"obs": draw[..., :OBS_DIM], "action": draw[..., OBS_DIM:], "phi": draw[..., 0],
               "reward": jnp.zeros((b, steps)), "done": done, "success": done & ((t // 6) % 2 == 0),
               "new_chunk": jnp.broadcast_to(t % 6 % N_ACT == 0, (b, steps))}
        batch, mask, _, tail = online.segment_transitions(state["tail"], seg, n_obs=N_OBS, n_action_steps=N_ACT,
                                                          horizon=HORIZON, gamma=0.995)
        info = {"episodes": done.sum(), "successes": seg["success"].sum(), "transitions": mask.sum(),
                "learner_step": learner.step, "where": jnp.zeros(3)}
        return dict(state, t=state["t"] + steps, tail=tail), batch, mask, info

    collect.init = init
    return collect


def test_online_arm_rounds_buffer_and_evaluations(tmp_path, actor, monkeypatch):
    c = raql.get_config("online")
    c.arms = ("raql", "online")
    c.rl = tiny_rl_config(eta=0.1)
    c.data.reward = "given"
    c.train.update(batch_size=8, num_steps=7, log_every_steps=2)
    c.online.update(worlds=2, collect_steps=5, updates_per_round=3, capacity=64, online_fraction=0.5)
    c.eval.every_steps = 3
    calls = []

    def evaluate(learner, step, arm):
        calls.append((arm, step))
        return {"success_rate": 0.25}

    data = memory_dataset([12, 10], [True, False])
    metrics, learners = rl_train.finetune(c, tmp_path, actor, rl_train.make_transitions(c, data), evaluate,
                                            fake_collector(5))
    rounds = json.loads((tmp_path / "train_log.json").read_text())["collection"]
    # Round 0 completes no start (6 steps of lookahead): a second round comes before any update.
    # Per world: 5 transitions per finished 6-frame episode, none of an open episode this short.
    assert [r["step"] for r in rounds] == [0, 0, 3, 6]
    assert [r["learner_step"] for r in rounds] == [0, 0, 3, 6]  # collected with the current learner
    assert [r["buffer_size"] for r in rounds] == [0, 10, 20, 30]
    assert [r["transitions"] for r in rounds] == [0, 10, 10, 10]
    assert [r["episodes"] for r in rounds] == [0, 2, 2, 2]  # episodes end at steps 5, 11, 17
    assert rounds[-1]["env_steps"] == 2 * 5 * 4 and rounds[-1]["total_episodes"] == 6
    assert rounds[-1]["total_successes"] == 4
    assert "where" not in rounds[0]
    assert int(learners["online"].step) == int(learners["raql"].step) == 7
    assert [s for a, s in calls if a == "online"] == [0, 3, 6, 7]
    assert [s for a, s in calls if a == "raql"] == [0, 3, 6, 7]
    assert metrics["online/buffer_size"] == 30 and np.isfinite(metrics["online/critic_loss"])
    assert metrics["online/eval_success_rate"] == 0.25
    for arm in ("raql", "online"):
        assert Checkpointer(tmp_path / arm / "checkpoints").latest_step() == 7
    assert not (tmp_path / "bc").exists()
    assert (tmp_path / "curves.png").stat().st_size > 0
    monkeypatch.setenv("RAQL_WORKDIR", str(tmp_path))
    ns = run_notebook("notebooks/04_raql.ipynb")  # draws the curves from the workdir
    assert sorted(ns["final"]) == ["online", "raql"] and ns["final"]["raql"]["step"] == 7
    assert ns["interval"](ns["final"]["raql"], "success_rate", "success_rate_lo", "success_rate_hi") == "0.250"
    with pytest.raises(ValueError, match="needs a collector"):
        rl_train.finetune(c, tmp_path, actor, None)


def test_sim_and_height_rewards_of_stored_frames():
    from sarm_jax.envs import make_env
    from sarm_jax.rl import online

    env = make_env("cube_lift")
    lift = env.config.lift_height
    obs = np.zeros((4, online.CUBE_Z + 4), np.float32)
    obs[:, online.CUBE_Z] = [0.025, lift + 0.01, 0.025, lift]
    data = episodes_dataset(obs, np.zeros((4, 2)), [4], [True])
    c = raql.get_config("offline")
    c.gamma = 0.5
    c.data.reward = "sim"  # r_j = 1 where frame j+1 has the cube at or above the lift height
    tr = rl_train.make_transitions(c, data, env)
    assert tr.reward[0] == pytest.approx(1 + 0.5 * 0 + 0.25 * 1) and list(tr.not_done) == [0, 0, 0]
    c.gamma = 1.0
    c.data.update(reward="delta", progress_source="height")  # telescopes: phi[3] - phi[t], phi = [0, 1, 0, 1]
    tr = rl_train.make_transitions(c, data, env)
    np.testing.assert_array_equal(tr.next_frames, [3, 3, 3])
    np.testing.assert_allclose(tr.reward, [1.0, 0.0, 1.0], atol=1e-6)


def test_reward_settings_refused():
    c = raql.get_config("online")
    c.data.labels = "labels.npz"
    with pytest.raises(ConfigError, match="set online.reward_model"):
        rl_train.check_rewards(c)
    c.online.reward_model = "sarm_workdir"
    rl_train.check_rewards(c)
    c.data.reward = "given"
    with pytest.raises(ConfigError, match="the online arm needs data.reward 'delta', 'progress' or 'sim'"):
        rl_train.check_rewards(c)
    c.data.update(reward="delta", progress_source="height")
    with pytest.raises(ConfigError, match="leave data.labels empty"):
        rl_train.check_rewards(c)
    c.data.update(labels="", reward="sim")
    rl_train.check_rewards(c)
    c.arms = ("raql", "offline")
    with pytest.raises(ConfigError, match="arms must be distinct names of"):
        rl_train.check_rewards(c)
    s = raql.get_config("online,smoke")
    assert s.arms == ("raql", "bc", "online") and s.online.worlds == 4 and s.data.progress_source == "height"
    rl_train.check_rewards(s)
    assert raql.get_config("online").online.worlds >= 1024
    with pytest.raises(ConfigError, match="choose one of 'offline' or 'online'"):
        raql.get_config("offline,online")
