"""Evaluators of a trained reward model, chosen by name in `config.evals` (big_vision style).

Each is a function `(EvalContext) -> dict` of flat metrics, run in the order named; the run's
final metrics are their union.  `demo_mse`: the hold-out Demo MSE; `paced_demo_mse`: the Demo
MSE of `eval.paced`, demonstrations whose pace varies; `rollouts`: the SE/PSE/FE classification
of `eval.rollouts`.  A new evaluator (policy success, say) is one more entry
of `EVALUATORS`.
"""

from __future__ import annotations

from pathlib import Path

from sarm_jax.configlib import ConfigError
from sarm_jax.reward.evaluators.context import EvalContext
from sarm_jax.reward.evaluators.demo_mse import evaluate_holdout, evaluate_paced
from sarm_jax.reward.evaluators.rollouts import evaluate_rollouts

EVALUATORS = {"demo_mse": evaluate_holdout, "paced_demo_mse": evaluate_paced, "rollouts": evaluate_rollouts}


def evaluate(config, model, data, learner, workdir) -> dict:
    """The metrics of every evaluator that `config.evals` names, in its order."""
    names = tuple(config.evals)
    unknown = [n for n in names if n not in EVALUATORS]
    if unknown:
        raise ConfigError(f"config.evals names unknown evaluators {unknown}; known: {sorted(EVALUATORS)}")
    ctx = EvalContext(config, model, data, learner, Path(workdir))
    out: dict = {}
    for name in names:
        out.update(EVALUATORS[name](ctx))
    return out
