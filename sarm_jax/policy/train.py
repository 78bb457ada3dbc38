"""Job body: train a diffusion policy by BC or RA-BC on one dataset, and evaluate it in MJX.

`train_and_evaluate(config, workdir)`:
  1. opens `config.data.path` (generated first when `config.data.generator` says so) as a
     `PolicyDataset`, optionally a named subset (`data.subset`, e.g. the fastest successful
     episodes) and, for RA-BC, joined with a whole-dataset progress label file (`data.labels`);
  2. trains `PolicyLearner` with data parallelism over all devices, checkpointing every
     `train.checkpoint_every_steps` and resuming from the latest checkpoint in the workdir
     (a checkpoint of a different model, mode or data is refused, naming the fields);
  3. at each step of `eval.at_steps` (and at the end) rolls the EMA policy out in
     `eval.worlds` MJX worlds of `config.task` (0: no evaluation) and logs success with Wilson
     intervals.

Outputs: checkpoints/, tensorboard/, train_log.csv, eval_<step>.json, success_curve.png,
rollouts_<step>.png (a strip of frames of a few worlds, when `eval.render` is on), metrics.json
(written by the launcher).  RA-BC's kappa is resolved here ("auto": `rabc.auto_kappa` over the
training set's successful episodes) and logged with the weight statistics of every logged step.
"""

from __future__ import annotations

import functools
import json
import math
import shutil
import time
from pathlib import Path

import jax
import numpy as np

from sarm_jax import parallel
from sarm_jax.checkpoints import Checkpointer, stored_metadata
from sarm_jax.configlib import ConfigError
from sarm_jax.fileio import atomic_write_csv, atomic_write_json
from sarm_jax.policy import rabc
from sarm_jax.policy.data import PolicyDataset
from sarm_jax.policy.learner import PolicyLearner

# Fields whose change makes a workdir's checkpoint another experiment (resume refused).
IDENTITY = ("mode", "policy", "model", "diffusion", "rabc", "data.path", "data.subset", "data.labels",
            "data.label_key", "task", "seed")


class PolicyTrainingError(RuntimeError):
    pass


def _get(config, dotted: str):
    node = config
    for part in dotted.split("."):
        node = node.get(part, None) if hasattr(node, "get") else None
        if node is None:
            return None
    return node.to_dict() if hasattr(node, "to_dict") else node


def _identity(config) -> dict:
    return json.loads(json.dumps({k: _get(config, k) for k in IDENTITY}, default=list))


def check_workdir(config, workdir: Path) -> None:
    """Refuses to resume a workdir whose checkpoint was trained with other settings."""
    meta = stored_metadata(Path(workdir) / "checkpoints")
    if meta is None or not config.train.get("resume", True):
        return
    stored, now = meta.get("identity", {}), _identity(config)
    differ = sorted(k for k in set(stored) | set(now) if stored.get(k) != now.get(k))
    if differ:
        raise ConfigError(f"{workdir}: its checkpoint was trained with other settings ({', '.join(differ)}); "
                          "use a new workdir or --config.train.resume=False to start over")


def label_path(config, workdir: Path) -> Path | None:
    """RA-BC's progress label file (`data.labels`, relative to the workdir), None for BC; raises
    `ConfigError` when RA-BC has none or it does not exist (called before data generation, so a
    typo costs no minutes)."""
    if config.mode != "rabc":
        return None
    d = config.data
    if not d.get("labels", ""):
        raise ConfigError("mode='rabc' needs data.labels: a progress label file from whole-dataset labelling "
                          "(configs/label_progress.py)")
    labels = Path(d.labels).expanduser()
    labels = labels if labels.is_absolute() else (Path(workdir) / labels).resolve()
    if not labels.is_file():
        raise ConfigError(f"data.labels: {labels} is not a file; expected the <name>.npz progress label file that "
                          "configs/label_progress.py writes (<dataset>/progress/sarm.npz)")
    return labels


def open_data(config, workdir: Path) -> PolicyDataset:
    d = config.data
    path = Path(d.path).expanduser()
    path = path if path.is_absolute() else (workdir / path).resolve()
    labels = label_path(config, workdir)
    p = config.policy
    return PolicyDataset.open(path, subset=d.get("subset", "") or None, labels=labels,
                              label_key=d.get("label_key", "progress_sparse"), n_obs_steps=int(p.n_obs_steps),
                              horizon=int(p.horizon), n_action_steps=int(p.n_action_steps))


def resolve_kappa(config, data: PolicyDataset) -> float | None:
    if config.mode != "rabc":
        return None
    kappa = config.rabc.kappa
    if isinstance(kappa, str) and kappa == "auto":
        lengths = data.successful_lengths()
        if len(lengths) == 0:
            raise ConfigError(f"{data.path}: rabc.kappa='auto' needs successful episodes to take L_5% from; "
                              "set rabc.kappa to a number")
        return float(rabc.auto_kappa(int(config.policy.n_action_steps), lengths))
    try:
        return float(kappa)
    except (TypeError, ValueError):
        raise ConfigError(f"rabc.kappa must be 'auto' or a positive number, got {kappa!r}") from None


def make_evaluator(config, n_worlds: int):
    """A jitted `fn(learner, keys) -> per-world results` for `config.task`'s MJX env, shared by
    every run of this process with the same task and rollout shape (a sweep compiles it once)."""
    p = config.policy
    env_overrides = tuple(sorted(dict(config.get("env", {}) or {}).items()))
    return _evaluator(config.task, env_overrides, int(config.eval.get("max_steps", 0) or 0), int(p.n_obs_steps),
                      int(p.n_action_steps), int(p.horizon), bool(config.eval.get("render", False)), int(n_worlds))


@functools.lru_cache(maxsize=4)
def _evaluator(task, env_overrides, max_steps, n_obs, n_action_steps, horizon, render, n_worlds):
    from sarm_jax.envs import make_env
    from sarm_jax.evaluators.policy_rollouts import make_policy_rollout, per_world_sampler

    env = make_env(task, **dict(env_overrides))
    max_steps = max_steps or int(env.config.max_steps)

    def run(learner, keys):
        # One DDIM draw per world from its own key: world i behaves as it would alone.
        rollout = make_policy_rollout(env, per_world_sampler(learner.act), n_obs=n_obs, n_action_steps=n_action_steps, max_steps=max_steps,
                                      horizon=horizon, record=("qpos",) if render else (),
                                      record_worlds=min(4, n_worlds))
        results, trace = rollout(keys)[:2]
        return results, trace

    return env, max_steps, jax.jit(run)


def _evaluate(config, evaluator, learner, step: int, workdir: Path) -> dict:
    from sarm_jax.evaluators.policy_rollouts import eval_keys, summarize, write_frame_strip

    env, max_steps, run = evaluator
    t0 = time.perf_counter()
    # Acting does not depend on the training mode, a static field: with it fixed, BC and RA-BC
    # policies of one shape share the compiled rollout.
    policy = learner.replace(mode="bc")
    results, trace = jax.device_get(run(policy, eval_keys(int(config.eval.seed), int(config.eval.worlds))))
    seconds = time.perf_counter() - t0
    summary = summarize(results, max_steps=max_steps, step_limits=tuple(config.eval.get("step_limits", ())) or None,
                        dt=float(env.dt))
    summary.update(step=step, eval_seconds=seconds)
    atomic_write_json(workdir / f"eval_{step}.json", summary)
    if config.eval.get("render", False) and "qpos" in trace:
        write_frame_strip(workdir / f"rollouts_{step}.png", env, np.asarray(trace["qpos"]),
                          np.asarray(results["length"])[: trace["qpos"].shape[0]])
    return summary


def _write_logs(workdir: Path, history: list[dict], evals: list[dict]) -> None:
    atomic_write_csv(workdir / "train_log.csv", history, sorted({k for h in history for k in h}))
    if evals:
        import matplotlib.pyplot as plt

        from sarm_jax import plotting

        fig, ax = plt.subplots(figsize=(5, 3.2))
        steps = [e["step"] for e in evals]
        rate = [e["success_rate"] for e in evals]
        lo = [e["success_rate_lo"] for e in evals]
        hi = [e["success_rate_hi"] for e in evals]
        ax.plot(steps, rate, marker="o")
        ax.fill_between(steps, lo, hi, alpha=0.25)
        ax.set_ylim(0, 1)
        ax.set_xlabel("training step")
        ax.set_ylabel("success rate (Wilson 95%)")
        plotting._save(fig, workdir / "success_curve.png")


def train_and_evaluate(config, workdir: str) -> dict[str, float]:
    workdir = Path(workdir)
    parallel.maybe_initialize_distributed()
    check_workdir(config, workdir)
    data = open_data(config, workdir)
    kappa = resolve_kappa(config, data)
    t = config.train
    batch_size, total = int(t.batch_size), int(t.num_steps)
    mesh = parallel.make_mesh()
    if batch_size % mesh.devices.size:
        raise ConfigError(f"train.batch_size={batch_size} is not divisible by the {mesh.devices.size} devices")
    learner = PolicyLearner.create(
        jax.random.key(int(config.seed)), config, data.obs_dim, data.action_dim, data.stats(), kappa=kappa,
        global_deltas=data.global_deltas() if config.mode == "rabc" and config.rabc.statistics == "global" else None)
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(learner.params))
    print(f"diffusion policy ({config.model.kind}, {config.mode}): {n_params / 1e6:.2f}M parameters, "
          f"{data.num_episodes} episodes / {data.num_frames} frames of {data.path}"
          + (f" ({config.data.subset})" if config.data.get("subset", "") else "")
          + (f", kappa {kappa:.4g}" if kappa is not None else "")
          + f"; {total} steps of batch {batch_size} on {mesh.devices.size} device(s)")

    if not t.get("resume", True) and (workdir / "checkpoints").exists():
        print(f"train.resume=False: deleting {workdir / 'checkpoints'} and starting over")
        shutil.rmtree(workdir / "checkpoints")
    ckpt = Checkpointer(workdir / "checkpoints")
    ckpt.save_metadata({"kind": "diffusion_policy", "identity": _identity(config), "config": config.to_dict(),
                        "obs_dim": data.obs_dim, "action_dim": data.action_dim, "kappa": kappa})
    if ckpt.latest_step() is not None:
        learner = ckpt.restore(learner)
        print(f"resuming from step {int(learner.step)}")
    learner = parallel.replicate(learner, mesh)
    start = int(learner.step)

    worlds = int(config.eval.worlds)  # 0: train only
    evaluator = make_evaluator(config, worlds) if worlds > 0 else None
    at_steps = [] if evaluator is None else sorted(
        {int(s) for s in config.eval.get("at_steps", ()) if 0 < int(s) <= total} | {total})
    history_path = workdir / "train_history.json"
    history = [h for h in (json.loads(history_path.read_text()) if history_path.exists() else []) if h["step"] <= start]
    evals = [json.loads((workdir / f"eval_{s}.json").read_text()) for s in at_steps
             if s <= start and (workdir / f"eval_{s}.json").exists()]

    from tensorboardX import SummaryWriter
    from tqdm import tqdm

    writer = SummaryWriter(str(workdir / "tensorboard"))
    log_every = max(1, int(t.log_every_steps))
    rng = np.random.default_rng([int(config.seed), 0x5A3])
    timed = None
    bar = tqdm(total=total, initial=start, desc="policy", disable=not t.get("progress", True))
    for step in range(start, total):
        # Batch `step` depends on (seed, step) only, so a resumed run draws what it would have.
        batch = data.sample(np.random.default_rng([int(config.seed), step]), batch_size)
        batch = {k: v for k, v in batch.items() if k in ("obs", "action", "progress_delta")}
        learner, info = learner.update(parallel.shard_batch(batch, mesh))
        done = step + 1
        bar.update(1)
        if timed is None:
            jax.block_until_ready(info)
            timed = (done, time.time())
        save = done % int(t.checkpoint_every_steps) == 0 or done in at_steps
        if done % log_every == 0 or save:
            scalars = {k: float(v) for k, v in jax.device_get(info).items()}
            if not all(math.isfinite(v) for v in scalars.values()):
                writer.close()
                raise PolicyTrainingError(f"non-finite policy loss at step {done} ({scalars}); stopped. "
                                          "Lower train.learning_rate or check the data.")
            entry = {"step": done, **scalars}
            if done > timed[0]:
                entry["steps_per_s"] = (done - timed[0]) / max(1e-9, time.time() - timed[1])
            for k, v in entry.items():
                if k != "step":
                    writer.add_scalar(k, v, done)
            history.append(entry)
            bar.set_postfix(loss=f"{scalars['loss']:.4f}")
            if save:
                ckpt.save(done, jax.device_get(learner))
                atomic_write_json(history_path, history)
            if done in at_steps:
                summary = _evaluate(config, evaluator, learner, done, workdir)
                evals.append(summary)
                for k in ("success_rate", "return_mean"):
                    if k in summary:
                        writer.add_scalar(f"eval/{k}", summary[k], done)
                print(f"step {done}: success {summary['success_rate']:.3f} "
                      f"[{summary['success_rate_lo']:.3f}, {summary['success_rate_hi']:.3f}] "
                      f"over {summary['n_worlds']} worlds")
            timed = (done, time.time())
    bar.close()
    writer.close()
    ckpt.close()
    atomic_write_json(history_path, history)
    _write_logs(workdir, history, evals)
    last = evals[-1] if evals else {}
    metrics = {"steps": float(int(learner.step)), "kappa": float(kappa) if kappa is not None else float("nan")}
    metrics.update({k: float(v) for k, v in (history or [{}])[-1].items() if k != "step"})
    for e in evals:
        metrics[f"success_rate@{e['step']}"] = float(e["success_rate"])
    metrics.update({f"eval_{k}": float(v) for k, v in last.items() if isinstance(v, (int, float))})
    return metrics
