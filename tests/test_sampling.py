import numpy as np
import pytest

from sarm_jax.data.labels import EpisodeLabels
from sarm_jax.data.sampling import SamplerError, WindowSampler, WindowSpec, full_window, rewind_indices, uniform, window_indices

SPEC = WindowSpec()  # N=8, G=30, R=4, p_rewind=0.8, p_perturb=0.2


def make_episode(episode_id, num_frames, task="fold", protocol="sparse"):
    # Progress that identifies its frame: y = t / (T - 1), stage = t // 100, tau = frac.
    t = np.arange(num_frames)
    return EpisodeLabels(episode_id, task, protocol, (t // 100).astype(np.int32),
                         ((t % 100) / 100).astype(np.float32), (t / (num_frames - 1)).astype(np.float32))


def test_window_layout_late_frame():
    idx, valid = window_indices(500, SPEC)
    np.testing.assert_array_equal(idx, [0, 290, 320, 350, 380, 410, 440, 470, 500])
    assert valid.all()


def test_window_layout_early_frame_clamps_and_masks_padding():
    idx, valid = window_indices(65, SPEC)
    np.testing.assert_array_equal(idx, [0, 0, 0, 0, 0, 0, 5, 35, 65])
    np.testing.assert_array_equal(valid, [1, 0, 0, 0, 0, 0, 1, 1, 1])
    idx, valid = window_indices(0, SPEC)
    np.testing.assert_array_equal(idx, [0] * 9)
    np.testing.assert_array_equal(valid, [1, 0, 0, 0, 0, 0, 0, 0, 1])
    # A frame exactly (N-1)G after the start is a real observation of frame 0, not padding.
    _, valid = window_indices(210, SPEC)
    assert valid.all()


def test_rewind_slots_run_backwards_and_mask_past_count_and_start():
    idx, valid = rewind_indices(500, 3, SPEC)
    np.testing.assert_array_equal(idx, [470, 440, 410, 380])
    np.testing.assert_array_equal(valid, [1, 1, 1, 0])
    idx, valid = rewind_indices(70, 4, SPEC)
    np.testing.assert_array_equal(idx[:2], [40, 10])
    np.testing.assert_array_equal(valid, [1, 1, 0, 0])


def test_full_window_vectorised_shape():
    idx, mask = full_window(np.array([[0, 100], [200, 300]]), np.array([[0, 1], [2, 4]]), SPEC)
    assert idx.shape == mask.shape == (2, 2, SPEC.length) == (2, 2, 13)
    assert idx.dtype == np.int32 and mask.dtype == bool


@pytest.fixture(scope="module")
def sampler():
    eps = [make_episode("a", 400), make_episode("b", 1000, task="unload", protocol="dense"),
           make_episode("c", 50)]
    return WindowSampler(eps, SPEC, seed=3)


def test_batch_shapes_and_dtypes(sampler):
    b = sampler.sample(0, 32)
    w = SPEC.length
    assert b["indices"].shape == b["mask"].shape == b["progress"].shape == (32, w)
    assert b["stage"].dtype == np.int32 and b["tau"].dtype == np.float32 and b["mask"].dtype == bool
    for key in ("episode", "frame", "rewind_count", "text_id", "perturbed", "protocol"):
        assert b[key].shape == (32,)


def test_targets_are_those_of_the_frames_shown_including_rewinds(sampler):
    b = sampler.sample(1, 256)
    for i in range(256):
        ep = sampler.episodes[b["episode"][i]]
        idx, t = b["indices"][i], b["frame"][i]
        assert 0 <= idx.min() and idx.max() < ep.num_frames  # never crosses episode boundaries
        assert idx[SPEC.observation_steps] == t  # the current frame is the last observation slot
        if b["perturbed"][i]:
            assert not b["progress"][i].any() and not b["stage"][i].any() and not b["tau"][i].any()
        else:
            np.testing.assert_array_equal(b["progress"][i], ep.progress[idx])
            np.testing.assert_array_equal(b["stage"][i], ep.stage[idx])
        k = b["rewind_count"][i]
        rew = slice(1 + SPEC.observation_steps, None)
        np.testing.assert_array_equal(b["mask"][i][rew], np.arange(1, 5) <= k)
        np.testing.assert_array_equal(idx[rew][:k], t - SPEC.frame_gap * np.arange(1, k + 1))


def test_decisions_are_per_sample_not_per_batch(sampler):
    b = sampler.sample(5, 128)
    assert 0 < b["perturbed"].sum() < 128
    assert len(set(b["rewind_count"].tolist())) >= 3
    assert len(set(b["episode"].tolist())) == 3
    # The perturbed samples and the rewound ones are not the same set of rows.
    assert (b["perturbed"] != (b["rewind_count"] > 0)).any()


def test_rates_follow_the_probabilities(sampler):
    b = sampler.sample(7, 4000)
    late = b["frame"] >= 4 * SPEC.frame_gap  # all four rewind slots available
    assert abs(b["perturbed"].mean() - 0.2) < 0.03
    assert abs((b["rewind_count"][late] > 0).mean() - 0.8) < 0.03
    counts = np.bincount(b["rewind_count"][late & (b["rewind_count"] > 0)], minlength=5)[1:]
    assert (np.abs(counts / counts.sum() - 0.25) < 0.04).all()  # k ~ U{1..4}
    # Frames are uniform over all 1450 frames: episode b holds 1000 of them.
    assert abs((b["episode"] == 1).mean() - 1000 / 1450) < 0.03


def test_wrong_instruction_is_never_the_own_task(sampler):
    b = sampler.sample(9, 2000)
    own = np.array([sampler.texts.index(sampler.episodes[e].task) for e in b["episode"]])
    assert (b["text_id"][~b["perturbed"]] == own[~b["perturbed"]]).all()
    assert (b["text_id"][b["perturbed"]] != own[b["perturbed"]]).all()
    # Other tasks of the dataset are valid wrong instructions too.
    assert "unload" in sampler.texts and "fold" in sampler.texts


def test_deterministic_from_seed_and_step(sampler):
    a, b = sampler.sample(11, 64), sampler.sample(11, 64)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    other = sampler.sample(12, 64)
    assert not np.array_equal(a["frame"], other["frame"])
    reseeded = WindowSampler(sampler.episodes, SPEC, seed=4).sample(11, 64)
    assert not np.array_equal(a["frame"], reseeded["frame"])


def test_a_slice_of_the_global_batch_equals_the_same_rows(sampler):
    full = sampler.sample(2, 64)
    part = sampler.sample(2, 16, offset=32)
    for k in full:
        np.testing.assert_array_equal(full[k][32:48], part[k])


def test_protocol_routing_index(sampler):
    b = sampler.sample(3, 200)
    dense = b["episode"] == 1
    assert (b["protocol"][dense] == 1).all() and (b["protocol"][~dense] == 0).all()


def test_no_rewind_and_no_perturbation_settings():
    s = WindowSampler([make_episode("a", 300)], WindowSpec(max_rewind=0, perturb_prob=0.0), seed=0)
    b = s.sample(0, 50)
    assert b["indices"].shape == (50, 9) and not b["rewind_count"].any() and not b["perturbed"].any()


def test_episode_windows_for_labelling(sampler):
    w = sampler.episode_windows(0)
    assert w["indices"].shape == (400, SPEC.length)
    np.testing.assert_array_equal(w["indices"][:, SPEC.observation_steps], np.arange(400))
    assert not w["mask"][:, 1 + SPEC.observation_steps:].any() and not w["perturbed"].any()
    with pytest.raises(SamplerError, match="has 400 frames"):
        sampler.episode_windows(0, [400])


def test_spec_validation_errors():
    with pytest.raises(SamplerError, match="frame_gap must be an integer >= 1"):
        WindowSpec(frame_gap=0)
    with pytest.raises(SamplerError, match="rewind_prob must be a probability"):
        WindowSpec(rewind_prob=1.5)
    with pytest.raises(SamplerError, match="unknown window settings"):
        WindowSpec.from_config({"frame_gap": 30, "gap": 2})
    with pytest.raises(SamplerError, match="protocol 'dense'"):
        WindowSampler([make_episode("a", 10, protocol="dense")], SPEC, protocols=("sparse",))


def test_uniform_stream_is_in_range_and_independent_of_batch_layout():
    u = uniform(1, 2, np.arange(10000), 0)
    assert 0 <= u.min() and u.max() < 1 and abs(u.mean() - 0.5) < 0.02
    np.testing.assert_array_equal(uniform(1, 2, np.arange(5, 10), 0), u[5:10])
    assert not np.array_equal(uniform(1, 2, np.arange(100), 1), u[:100])
