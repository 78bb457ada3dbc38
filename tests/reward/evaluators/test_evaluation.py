import numpy as np
import pytest

from sarm_jax.reward.evaluators.demo_mse import demo_mse
from sarm_jax.reward.evaluators.rollouts import (EvaluationError, class_success, classify_rollouts, last_third_mean,
                                                 rollout_report, rollout_score)


def test_se_needs_final_and_last_third():
    se = np.linspace(0, 1, 30)  # final 1.0, last-third mean ~0.83
    late_jump = np.r_[np.zeros(29), 0.9]  # final > 0.8 but last third mean 0.09
    low_final = np.r_[np.full(29, 0.9), 0.7]
    labels = classify_rollouts([se, late_jump, low_final])
    assert labels[0] == "SE" and labels[1] != "SE" and labels[2] != "SE"


def test_last_third_window():
    assert last_third_mean(np.arange(9.0)) == pytest.approx(7.0)  # frames 6, 7, 8
    assert last_third_mean(np.array([0.0, 0.0, 1.0])) == 1.0


def test_pse_fe_split_at_the_median_of_non_se_means():
    curves = [np.full(10, m) for m in (0.1, 0.2, 0.4, 0.5)] + [np.linspace(0, 1, 10)]
    assert classify_rollouts(curves) == ["FE", "FE", "PSE", "PSE", "SE"]


def test_tie_at_xi_is_pse():
    # Odd count: the median rollout itself sits exactly at xi and is PSE (>=).
    curves = [np.full(6, m) for m in (0.1, 0.3, 0.5)]
    assert classify_rollouts(curves) == ["FE", "PSE", "PSE"]
    # Equal means all tie at xi.
    assert classify_rollouts([np.full(4, 0.2)] * 3) == ["PSE"] * 3


def test_se_rollouts_do_not_move_xi():
    curves = [np.full(10, 0.1), np.full(10, 0.3)] + [np.ones(10)] * 5
    assert classify_rollouts(curves) == ["FE", "PSE"] + ["SE"] * 5


def test_score_and_breakdown():
    truth = ["SE", "SE", "PSE", "PSE", "FE", "FE"]
    pred = ["SE", "PSE", "PSE", "PSE", "FE", "SE"]
    assert rollout_score(pred, truth) == pytest.approx((4 - 2) / 6)
    assert class_success(pred, truth) == {"SE": (1, 2), "PSE": (2, 2), "FE": (1, 2)}
    assert rollout_score(truth, truth) == 1.0


def test_report_from_curves():
    curves = [np.linspace(0, 1, 12), np.full(12, 0.5), np.full(12, 0.05)]
    r = rollout_report(curves, ["SE", "PSE", "FE"])
    assert r["labels"] == ["SE", "PSE", "FE"] and r["rho"] == 1.0 and r["SE_correct"] == 1


def test_demo_mse_weights_every_frame_once():
    assert demo_mse([np.zeros(2), np.zeros(6)], [np.ones(2), np.zeros(6)]) == pytest.approx(2 / 8)


def test_errors():
    with pytest.raises(EvaluationError, match="unknown rollout class 'OK'"):
        rollout_score(["OK"], ["SE"])
    with pytest.raises(EvaluationError, match="rollout 1 has an empty"):
        classify_rollouts([[0.1], []])
    with pytest.raises(EvaluationError, match="episode 0: predicted shape"):
        demo_mse([np.zeros(3)], [np.zeros(4)])
