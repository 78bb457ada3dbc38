"""Annotation, mistake-segment, outcome and return helpers (pure, no physics)."""

import jax.numpy as jnp
import numpy as np
import pytest

from sarm_jax.data.annotations import Subtask, check_trajectory
from sarm_jax.envs import cube_lift, unload
from sarm_jax.envs.base import discounted_returns
from sarm_jax.envs.rollouts import mistake_segments, outcome_class, stage_annotations

NAMES = ("a", "b", "c")


def test_stage_annotations_tile_and_handle_retries():
    # a retry falls back from stage 1 to 0: the failed attempt belongs to subtask "a"
    stages = [0, 0, 1, 1, 0, 0, 1, 2, 2, 2]
    subs = stage_annotations(np.array(stages), NAMES)
    assert subs == [Subtask("a", 0, 5), Subtask("b", 6, 6), Subtask("c", 7, 9)]
    assert check_trajectory(subs, NAMES, num_frames=10).kept


def test_stage_annotations_unfinished_are_incomplete():
    stages = np.array([0, 0, 1, 1, 2, 2])
    assert stage_annotations(stages, NAMES) == [Subtask("a", 0, 1), Subtask("b", 2, 3), Subtask("c", 4, 5)]
    partial = stage_annotations(stages, NAMES, finished=False)
    assert partial == [Subtask("a", 0, 1), Subtask("b", 2, 3)]
    assert check_trajectory(partial, NAMES, num_frames=6).reason == "missing_subtask"


def test_stage_map_for_sparse_protocols():
    lift = stage_annotations(np.array([0, 0, 1, 1, 2, 3, 4, 5]), cube_lift.SPARSE, cube_lift.SPARSE_STAGE_MAP)
    assert lift == [Subtask(cube_lift.SPARSE[0], 0, 3), Subtask(cube_lift.SPARSE[1], 4, 7)]
    m = unload.sparse_stage_map(2)
    assert m.tolist() == [0, 0, 0, 0, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3]
    protos = unload.protocols(2)
    assert protos["sparse"] == ("pick up the first cube", "place the first cube in the target area",
                                "pick up the second cube", "place the second cube in the target area")
    assert len(protos["dense"]) == 14 and protos["dense"][7] == "reach the second cube"


def test_stage_annotations_rejects_bad_input():
    with pytest.raises(ValueError, match="non-empty 1-D"):
        stage_annotations(np.zeros((0,), int), NAMES)
    with pytest.raises(ValueError, match="out of range for 3 subtask names"):
        stage_annotations(np.array([0, 3]), NAMES)


def test_mistake_segments_and_outcomes():
    assert mistake_segments([0, 1, 1, 0, 0, 1]) == [(1, 2), (5, 5)]
    assert mistake_segments([0, 0]) == []
    assert outcome_class(True, True, 1) == "SE"
    assert outcome_class(False, True, 0) == "PSE"
    assert outcome_class(False, False, 2) == "PSE"
    assert outcome_class(False, False, 0) == "FE"


def test_discounted_returns():
    r = jnp.array([1.0, 0.0, 1.0, 1.0])
    g = discounted_returns(r, 0.5)
    np.testing.assert_allclose(g, [1 + 0.25 + 0.125, 0.5 + 0.25, 1.5, 1.0])
    # a terminal step cuts the return (auto-reset batches)
    g = discounted_returns(r, 0.5, done=jnp.array([False, True, False, False]))
    np.testing.assert_allclose(g, [1.0, 0.0, 1.5, 1.0])
    # paper gamma: 1000 steps of reward 1 -> (1 - 0.995^1000) / 0.005
    g0 = discounted_returns(jnp.ones((2, 1000)))[:, 0]
    np.testing.assert_allclose(g0, (1 - 0.995**1000) / 0.005, rtol=1e-4)
