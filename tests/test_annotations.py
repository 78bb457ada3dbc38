import jax
import numpy as np
import pytest

from sarm_jax.data import annotations as ann
from sarm_jax.data.annotations import AnnotationError, Subtask, check_trajectory, frame_targets, progress_from_stage_tau, temporal_proportions, validate_trajectories

AB = ["A", "B"]
EP1 = [("A", 0, 3), ("B", 4, 9)]
EP2 = [("A", 0, 7), ("B", 8, 9)]


def test_worked_example_of_design_notes():
    alpha = temporal_proportions([EP1, EP2], AB)
    np.testing.assert_allclose(alpha, [0.6, 0.4], atol=1e-12)
    y = frame_targets(EP1, alpha, 10, AB).progress
    assert y[0] == pytest.approx(0.0, abs=1e-7)
    assert y[3] == pytest.approx(0.6, abs=1e-6)
    assert y[4] == pytest.approx(0.6, abs=1e-6)
    assert y[6] == pytest.approx(0.76, abs=1e-6)
    assert y[9] == pytest.approx(1.0, abs=1e-6)


def test_targets_of_every_frame_of_episode_one():
    t = frame_targets(EP1, [0.6, 0.4], 10, AB)
    np.testing.assert_array_equal(t.stage, [0, 0, 0, 0, 1, 1, 1, 1, 1, 1])
    np.testing.assert_allclose(t.tau, [0, 1 / 3, 2 / 3, 1, 0, 0.2, 0.4, 0.6, 0.8, 1.0], atol=1e-6)
    np.testing.assert_allclose(t.progress, [0, 0.2, 0.4, 0.6, 0.6, 0.68, 0.76, 0.84, 0.92, 1.0], atol=1e-6)
    assert t.stage.dtype == np.int32 and t.tau.dtype == np.float32 and t.progress.dtype == np.float32


def test_before_gap_and_after_rules():
    # T=12: idle frames 0-1, A=[2,4], gap 5-6, B=[7,9], idle 10-11.
    subs = [("A", 2, 4), ("B", 7, 9)]
    t = frame_targets(subs, [0.25, 0.75], 12, AB)
    np.testing.assert_array_equal(t.stage, [0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1])
    np.testing.assert_allclose(t.tau, [0, 0, 0, 0.5, 1, 1, 1, 0, 0.5, 1, 1, 1])
    np.testing.assert_allclose(t.progress, [0, 0, 0, 0.125, 0.25, 0.25, 0.25, 0.25, 0.625, 1, 1, 1])


def test_one_frame_subtask_has_tau_one():
    t = frame_targets([("A", 0, 0), ("B", 1, 4)], [0.2, 0.8], 5, AB)
    assert t.tau[0] == 1.0 and t.progress[0] == pytest.approx(0.2)


def test_priors_use_share_of_annotated_frames_and_sum_to_one():
    # With gaps, the prior is the share of the annotated frames (sarm_jax/data/annotations.py).
    alpha = temporal_proportions([[("A", 0, 1), ("B", 5, 10)], [("A", 3, 8), ("B", 9, 10)]], AB)
    np.testing.assert_allclose(alpha, [np.mean([2 / 8, 6 / 8]), np.mean([6 / 8, 2 / 8])])
    assert alpha.sum() == pytest.approx(1.0)


def test_priors_ignore_discarded_and_mistake_trajectories():
    bad = [("B", 0, 3), ("A", 4, 9)]  # out of order
    alpha = temporal_proportions([EP1, EP2, bad], AB)
    np.testing.assert_allclose(alpha, [0.6, 0.4])
    alpha = temporal_proportions([EP1, EP2], AB, mistakes=[[], [(0, 1)]])
    np.testing.assert_allclose(alpha, [0.4, 0.6])


def test_accepts_plain_tuples_subtasks_and_mappings():
    mixed = [Subtask("A", 0, 3), {"name": "B", "start": 4, "end": 9}]
    np.testing.assert_allclose(frame_targets(mixed, [0.6, 0.4], 10, AB).progress,
                               frame_targets(EP1, [0.6, 0.4], 10, AB).progress)
    assert ann.as_subtask(["A", np.int64(2), 5]) == Subtask("A", 2, 5)


@pytest.mark.parametrize("subtasks,num_frames,reason", [
    ([("A", 0, 3)], 10, ann.MISSING),
    ([("A", 0, 3), ("B", 4, 7), ("A", 8, 9)], 10, ann.REPEATED),
    ([("B", 0, 3), ("A", 4, 9)], 10, ann.OUT_OF_ORDER),
    ([("A", 0, 4), ("B", 4, 9)], 10, ann.OVERLAPPING),
    ([("A", 0, 3), ("B", 4, 10)], 10, ann.OUT_OF_RANGE),
    ([("A", 0, 3), ("C", 4, 9)], 10, ann.UNKNOWN),
])
def test_each_discard_reason(subtasks, num_frames, reason):
    verdict = check_trajectory(subtasks, AB, num_frames, trajectory="ep7")
    assert verdict.reason == reason and not verdict.kept and verdict.detail


def test_mistake_segments_exclude_an_otherwise_valid_trajectory():
    assert check_trajectory(EP1, AB, 10).kept
    verdict = check_trajectory(EP1, AB, 10, mistakes=[(2, 5)])
    assert verdict.reason == ann.MISTAKE


def test_summary_counts_by_reason_and_names_first_example():
    annotations = [EP1, EP2, [("A", 0, 3)], [("B", 0, 3), ("A", 4, 9)], [("A", 0, 3)], EP1]
    verdicts, summary = validate_trajectories(
        annotations, AB, num_frames=[10] * 6, mistakes=[[], [], [], [], [], [(1, 2)]],
        ids=["e0", "e1", "e2", "e3", "e4", "e5"],
    )
    assert [v.kept for v in verdicts] == [True, True, False, False, False, False]
    assert summary.total == 6 and summary.kept == 2
    assert summary.not_kept == {ann.MISSING: 2, ann.OUT_OF_ORDER: 1, ann.MISTAKE: 1}
    assert summary.examples[ann.MISSING].startswith("e2:")
    text = str(summary)
    assert "2/6 trajectories kept" in text and "discarded 2: missing_subtask" in text
    assert "excluded 1: mistake_segment" in text


@pytest.mark.parametrize("subtasks,message", [
    ([("A", -1, 3), ("B", 4, 9)], "subtask 'A': start frame must be >= 0, got -1"),
    ([("A", 0, 3.5), ("B", 4, 9)], "subtask 'A': end frame must be an integer, got 3.5"),
    ([("A", 0, 3), ("B", 9, 4)], "subtask 'B': end frame 4 is before start frame 9"),
    ([("A", 0, True), ("B", 4, 9)], "end frame must be an integer, got True"),
    ([("A", 0)], "expected a (name, start, end) subtask"),
])
def test_malformed_input_raises_naming_trajectory_and_subtask(subtasks, message):
    with pytest.raises(AnnotationError) as e:
        check_trajectory(subtasks, AB, trajectory="episode_42")
    assert "trajectory 'episode_42'" in str(e.value) and message in str(e.value)
    assert isinstance(e.value, ValueError)


def test_empty_or_duplicate_protocol_raises():
    with pytest.raises(AnnotationError, match="protocol is empty"):
        temporal_proportions([EP1], [])
    with pytest.raises(AnnotationError, match="more than once"):
        temporal_proportions([EP1], ["A", "A"])


def test_no_usable_trajectory_raises_with_summary():
    with pytest.raises(AnnotationError, match="(?s)no trajectory is usable.*missing_subtask"):
        temporal_proportions([[("A", 0, 3)]], AB)


def test_frame_targets_rejects_invalid_trajectory_and_bad_priors():
    with pytest.raises(AnnotationError, match="out_of_order"):
        frame_targets([("B", 0, 3), ("A", 4, 9)], [0.5, 0.5], 10, AB, trajectory="x")
    with pytest.raises(AnnotationError, match="has 8 frames"):
        frame_targets(EP1, [0.5, 0.5], 8, AB)
    with pytest.raises(AnnotationError, match="sum to 1"):
        frame_targets(EP1, [0.5, 0.6], 10, AB)
    with pytest.raises(AnnotationError, match="2 subtasks"):
        frame_targets(EP1, [0.2, 0.3, 0.5], 10, AB)


def test_progress_from_stage_tau_matches_labels_and_jits():
    alpha = np.array([0.6, 0.4])
    t = frame_targets(EP1, alpha, 10, AB)
    y = jax.jit(progress_from_stage_tau)(t.stage, t.tau, alpha)
    np.testing.assert_allclose(np.asarray(y), t.progress, atol=1e-6)


def test_progress_from_stage_tau_with_per_sample_priors():
    priors = np.array([[0.6, 0.4, 0.0], [0.2, 0.3, 0.5]])  # e.g. sparse and dense rows
    stage = np.array([[1, 2], [1, 2]])
    tau = np.array([[0.5, 1.0], [0.5, 1.0]])
    y = np.asarray(jax.jit(progress_from_stage_tau)(stage, tau, priors[:, None, :]))
    np.testing.assert_allclose(y, [[0.6 + 0.2, 1.0], [0.2 + 0.15, 1.0]], atol=1e-6)


@pytest.mark.parametrize("mistakes,num_frames,message", [
    ([(5,)], 10, "segment 0 must be a pair [start, end] of integer frames, got (5,)"),
    ("abc", 10, "field 'mistakes' must be a list of [start, end] frame pairs, got 'abc'"),
    ([(2, 3), (8, 10)], 10, "segment 1 [8, 10] must satisfy 0 <= start <= end < num_frames (10)"),
    ([(-1, 2)], None, "segment 0 [-1, 2] must satisfy 0 <= start <= end < num_frames"),
    ([(True, 2)], 10, "segment 0 must be a pair [start, end] of integer frames, got (True, 2)"),
])
def test_malformed_mistake_segments_raise_instead_of_excluding(mistakes, num_frames, message):
    with pytest.raises(AnnotationError) as e:
        check_trajectory(EP1, AB, num_frames, mistakes=mistakes, trajectory="ep7")
    assert str(e.value).startswith("trajectory 'ep7': field 'mistakes'") and str(e.value).endswith(message)
    with pytest.raises(AnnotationError, match="trajectory 'ep7': field 'mistakes'"):
        validate_trajectories([EP1], AB, None if num_frames is None else [num_frames], [mistakes], ids=["ep7"])


def test_valid_mistake_segments_in_any_sequence_form_exclude():
    for mistakes in ([(2, 5)], [[9, 9]], np.array([[0, 9]], np.int32)):
        assert check_trajectory(EP1, AB, 10, mistakes=mistakes).reason == ann.MISTAKE
    assert check_trajectory(EP1, AB, 10, mistakes=np.zeros((0, 2), np.int32)).kept


@pytest.mark.parametrize("num_frames", [0, -3, 10.0, True])
def test_num_frames_must_be_an_integer_of_at_least_one(num_frames):
    with pytest.raises(AnnotationError, match=r"^trajectory 'ep7': field 'num_frames' must be an integer >= 1, got "):
        check_trajectory(EP1, AB, num_frames, trajectory="ep7")
