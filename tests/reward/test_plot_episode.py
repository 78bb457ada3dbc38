"""`python -m sarm_jax.reward.plot_episode`: one episode's stage probabilities and progress beside
its label, from a tiny trained checkpoint; bad input gives one `error:` line."""

from pathlib import Path

import numpy as np
import pytest

from sarm_jax import launcher
from sarm_jax.reward.data import load_reward_data
from sarm_jax.reward.plot_episode import main, plot_episode

from test_train import data_dir, tiny_config  # noqa: F401  (module-scoped data fixture)

pytestmark = pytest.mark.compile_bound

SPARSE = ("approach", "grasp", "deliver")
DENSE = ("approach", "align", "grasp", "lift", "deliver")


@pytest.fixture(scope="module")
def trained(data_dir, tmp_path_factory):  # noqa: F811
    """A sparse + dense SARM trained by the launcher for 2 steps."""
    c = tiny_config(data_dir, max_steps=2, checkpoint_every_steps=2)
    c.evals, c.eval.rollouts.generator = (), ""
    wd = tmp_path_factory.mktemp("trained")
    launcher.run_job(c, wd)
    return wd


def test_plot_shows_each_stage_probability_and_the_progress_beside_the_label(data_dir, trained, tmp_path):  # noqa: F811
    from sarm_jax.data.progress import read_progress
    from sarm_jax.reward.labelling import label_dataset

    labels = {e.episode_id: e for e in load_reward_data(tiny_config(data_dir)).train}
    episode = next(k.partition("/")[2] for k, e in labels.items() if e.protocol == "sparse")
    truth = labels[f"sparse/{episode}"]
    out = plot_episode(trained, data_dir / "sparse", episode, output=tmp_path / "plots/ep.png", batch_size=32)
    assert out.png == tmp_path / "plots/ep.png"
    assert out.png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.png.stat().st_size > 10_000
    with np.load(out.png.with_suffix(".npz")) as z:
        saved = {k: z[k] for k in z.files}
    assert sorted(saved) == ["frame", "label_progress", "label_stage", "progress", "stage_names", "stage_probs"]
    for k, v in out.arrays.items():
        np.testing.assert_array_equal(saved[k], v)
    t = truth.num_frames
    np.testing.assert_array_equal(saved["frame"], np.arange(t))
    assert saved["progress"].shape == (t,) and saved["stage_probs"].shape == (t, 3)
    assert tuple(saved["stage_names"]) == SPARSE
    np.testing.assert_allclose(saved["stage_probs"].sum(-1), 1.0, atol=1e-5)
    # The label is the target the model trains on for this episode (priors of the training data).
    np.testing.assert_allclose(saved["label_progress"], truth.progress, atol=1e-6)
    np.testing.assert_array_equal(saved["label_stage"], truth.stage)
    # Progress is y = P_{k-1} + alpha_k * tau of the most probable stage k.
    priors = load_reward_data(tiny_config(data_dir)).proportions["sparse"]
    edges = np.concatenate([[0.0], np.cumsum(priors)])
    k = saved["stage_probs"].argmax(-1)
    assert ((saved["progress"] >= edges[k] - 1e-5) & (saved["progress"] <= edges[k + 1] + 1e-5)).all()
    # The same progress as labelling the whole dataset (another path through the model).
    from sarm_jax.reward.model import RewardModel

    model, learner = RewardModel.from_checkpoint(trained)
    z = read_progress(label_dataset(model, learner, data_dir / "sparse", output=tmp_path / "labels", batch_size=32))
    i = list(z["episode_ids"]).index(episode)
    np.testing.assert_allclose(saved["progress"], z["progress_sparse"][z["offsets"][i]:z["offsets"][i + 1]], atol=1e-5)

    dense = plot_episode(trained, data_dir / "dense", "2", head="dense", output=tmp_path / "dense.png", batch_size=32)
    assert dense.arrays["stage_probs"].shape[1] == 5 and tuple(dense.arrays["stage_names"]) == DENSE


@pytest.mark.parametrize("args, message", [
    (["--episode=nope"], "error: episode 'nope' is not in {data}: it has 12 episodes, ids sparse_sparse_0000,"
                         " sparse_sparse_0001, sparse_sparse_0002, ... (or an index 0-11)"),
    (["--episode=12"], "error: episode '12' is not in {data}: it has 12 episodes"),
    (["--episode=0", "--head=middle"], "error: head 'middle': the model's heads are ['sparse', 'dense']"),
])
def test_bad_input_is_one_error_line(data_dir, trained, tmp_path, capsys, args, message):  # noqa: F811
    code = main([f"--checkpoint={trained}", f"--dataset={data_dir / 'sparse'}", f"--output={tmp_path / 'x.png'}",
                 *args])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith(message.format(data=data_dir / "sparse")) and err.count("\n") == 1, err
    assert not (tmp_path / "x.png").exists()


def test_a_path_without_a_checkpoint_is_one_error_line(data_dir, tmp_path, capsys):  # noqa: F811
    code = main([f"--checkpoint={tmp_path / 'missing'}", f"--dataset={data_dir / 'sparse'}", "--episode=0"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "no such directory" in err and not (tmp_path / "missing").exists()
