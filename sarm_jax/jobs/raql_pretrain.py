"""Job: RA-QL's `:pretrain` protocol (configs/raql.py:pretrain), every stage in order, each
resumable and skipped when done (the style of `sarm_jax.jobs.table3`, whose `_stage`, `_apply`,
`label_config` and `REPO` it reuses).

Under <workdir>/:
  data/<set>/          the expert set (`config.data.set`, default `lift_rl_demos` of
                       configs/make_sim_dataset.py:cube_lift: 300 expert demonstrations, the first
                       100 annotated under the sparse and dense protocols), and only that set,
                       written by the make_sim_dataset job (data/metrics.json marks it done);
  policy/              BC pre-training of the diffusion transformer policy on the whole expert
                       set (configs/policy_sim.py, `model.kind="transformer"`, `mode="bc"`, the
                       overrides of `config.policy`);
  reward_<rm>/         the reward model (configs/sim_sarm.py:`config.reward_arg`, by default the
                       `state` variant: encoder kind "env_state", so that the same model also
                       scores MJX worlds in the loop, sarm_jax/rl/inloop_reward.py) trained on the
                       annotated episodes of the expert set: one dataset entry whose `protocol`
                       is empty, so both annotation protocols train the model's twin heads;
                       episodes without annotations carry no labels and are not trained on
                       (`sarm_jax.data.labels.build_labels`), and the set's deterministic 10 %
                       hold-out of the annotated episodes is the Demo MSE hold-out;
  label_<rm>/          whole-dataset labelling of the expert set by that model
                       (configs/label_progress.py): the labels land in
                       data/<set>/progress/<rm>.npz, what configs/raql.py:offline reads as
                       `data.labels`;
  metrics.json         per stage (`data/`, `policy/`, `reward/`, `labels/`) its final metrics;
  outputs.json         the paths of every stage's outputs;
  next_command.txt     the follow-up command, configs/raql.py:offline (`config.next`) from this
                       policy with these labels (also printed); next_command_online.txt the
                       same for :online with the reward model in the loop, when that model reads
                       simulator state.
A stage whose metrics.json exists is not run again, so the job continues where it stopped.
"""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import ml_collections

from sarm_jax.configlib import ConfigError, load_config
from sarm_jax.fileio import atomic_write_json, atomic_write_text
# Private helpers of the Table 3 job, shared on purpose (one definition of a staged run).
from sarm_jax.jobs.table3 import REPO, _apply, _stage, label_config

STAGES = ("data", "policy", "reward", "labels")


def flat(section, prefix: str = "") -> dict:
    """A nested override section as `{"a.b": value}` (what `configlib.apply_overrides` takes)."""
    out = {}
    for key in section.keys():
        value = section[key]
        if isinstance(value, ml_collections.ConfigDict):
            out.update(flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def data_config(config, root: Path) -> ml_collections.ConfigDict:
    """configs/make_sim_dataset.py (`data.sim_arg`) reduced to the one set `data.set`, resized by
    `data.episodes` / `data.annotate` (0: the generator's) and renamed by `data.name`."""
    d = config.data
    sim = load_config(f"{REPO / 'configs/make_sim_dataset.py'}:{d.sim_arg}")
    specs = [s for s in sim.sets if s.name == d.set]
    if not specs:
        raise ConfigError(f"data.set={d.set!r}: configs/make_sim_dataset.py:{d.sim_arg} has no such set; "
                          f"it has {[s.name for s in sim.sets]}")
    spec = ml_collections.ConfigDict(specs[0].to_dict())
    if int(d.episodes) > 0:
        spec.episodes = int(d.episodes)
    if int(d.annotate) > 0:
        spec.annotate = int(d.annotate)
    spec.annotate = min(int(spec.annotate), int(spec.episodes))
    if d.name:
        spec.name = d.name
    sim.sets = (spec,)
    if int(d.render_processes) > 0:
        sim.render_processes = int(d.render_processes)
    return sim


def expert_entry(sim, root: Path) -> ml_collections.ConfigDict:
    """The expert set as a dataset entry of the policy and reward configs
    (configs/policy_sim.py's `set_entry`), at its absolute path under <root>/data/."""
    from configs.policy_sim import set_entry

    spec = sim.sets[0]
    return set_entry(sim, spec, str(root / "data" / spec.name))


def policy_config(config, entry) -> ml_collections.ConfigDict:
    """configs/policy_sim.py:`policy_arg` on the whole expert set, with the overrides of
    `config.policy` (the transformer denoiser, BC)."""
    c = load_config(f"{REPO / 'configs/policy_sim.py'}" + (f":{config.policy_arg}" if config.policy_arg else ""))
    c.seed = int(config.seed)
    c.data = ml_collections.ConfigDict(entry.to_dict())
    return _apply(c, flat(config.policy))


def reward_config(config, entry, root: Path) -> ml_collections.ConfigDict:
    """configs/sim_sarm.py:`reward_arg` (+ `rewind` for `reward_model="rewind"`) trained on the
    annotated episodes of the expert set, with the overrides of `config.reward`.  SE/PSE/FE
    rollouts (sim_sarm's own) are generated into <root>/data/reward_rollouts only when
    `evals` names the rollouts evaluator."""
    arg = [a for a in (config.reward_arg, "rewind" if config.reward_model == "rewind" else "") if a]
    c = load_config(f"{REPO / 'configs/sim_sarm.py'}" + (f":{','.join(arg)}" if arg else ""))
    c.seed = int(config.seed)
    # One entry, both protocols: the set's annotated episodes carry sparse and dense annotations.
    c.data.datasets = ml_collections.ConfigDict({"expert": {
        "path": entry.path, "protocol": "", "generator": entry.generator, "generate": entry.generate.to_dict()}})
    c = _apply(c, flat(config.reward))
    if "rollouts" in tuple(c.evals):
        c.eval.rollouts.path = str(root / "data" / "reward_rollouts")
    else:
        c.eval.rollouts = ml_collections.ConfigDict({"path": "", "generator": ""})
    return c


def labels_path(config, entry) -> Path:
    return Path(entry.path) / "progress" / f"{config.reward_model}.npz"


def next_commands(config, root: Path, entry, reward_dir: Path) -> dict[str, str]:
    """The follow-up launch commands: "offline" (always) and "online" (a reward model that reads
    simulator state can score the online worlds), each `python launch.py ...` from the repo root."""
    n = config.next
    common = [f"--config.pretrained={root / 'policy'}", f"--config.data.path={entry.path}",
              f"--config.data.labels={labels_path(config, entry)}"]
    if config.reward_model == "rewind":
        common.append("--config.data.label_key=progress")
    common += [f"--config.{k}={v}" for k, v in flat(n.overrides).items()]
    out = {"offline": ["python", "launch.py", f"--config={n.config}:offline",
                       f"--workdir={root / n.workdir}", *common]}
    rconf = json.loads((reward_dir / "config.json").read_text())
    if rconf.get("encoder", {}).get("kind") == "env_state":
        out["online"] = ["python", "launch.py", f"--config={n.config}:online", f"--workdir={root / n.online_workdir}",
                         *common, f"--config.online.reward_model={reward_dir}"]
    return {k: " ".join(shlex.quote(a) for a in v) for k, v in out.items()}


def data_summary(path: Path) -> dict[str, float]:
    """Episode, frame and annotation counts of the expert set (annotated: under any protocol;
    `annotated_train`: those the reward model trains on, the rest its hold-out)."""
    from sarm_jax.data.rlds import EpisodeDataset

    ds = EpisodeDataset.open(path, quiet=True)
    metas = [ds.metadata(i) for i in range(len(ds))]
    annotated = [m for m in metas if m["annotations"]]
    return {"episodes": float(len(metas)), "frames": float(sum(int(m["num_frames"]) for m in metas)),
            "annotated": float(len(annotated)),
            "annotated_train": float(sum(1 for m in annotated if m["split"] == "train")),
            "annotated_holdout": float(sum(1 for m in annotated if m["split"] == "holdout")),
            "successful": float(sum(1 for m in metas if m.get("tags", {}).get("success") == "true"))}


def run(config, workdir: str) -> dict[str, float]:
    root = Path(workdir).resolve()
    if config.reward_model not in ("sarm", "rewind"):
        raise ConfigError(f"reward_model must be 'sarm' or 'rewind', got {config.reward_model!r}")
    rm = config.reward_model
    sim = data_config(config, root)
    entry = expert_entry(sim, root)
    dirs = {"data": root / "data", "policy": root / "policy", "reward": root / f"reward_{rm}",
            "labels": root / f"label_{rm}"}
    metrics: dict[str, dict] = {}
    metrics["data"] = _stage(sim, dirs["data"])
    metrics["data"] = {**data_summary(Path(entry.path)), **metrics["data"]}
    metrics["policy"] = _stage(policy_config(config, entry), dirs["policy"])
    metrics["reward"] = _stage(reward_config(config, entry, root), dirs["reward"])
    metrics["labels"] = _stage(label_config(config, dirs["reward"], Path(entry.path), rm), dirs["labels"])
    labels = labels_path(config, entry)
    commands = next_commands(config, root, entry, dirs["reward"])
    atomic_write_text(root / "next_command.txt", commands["offline"] + "\n")
    if "online" in commands:
        atomic_write_text(root / "next_command_online.txt", commands["online"] + "\n")
    atomic_write_json(root / "outputs.json", {
        "dataset": entry.path, "policy": str(dirs["policy"]), "reward_model": str(dirs["reward"]),
        "labels": str(labels), "label_key": "progress" if rm == "rewind" else "progress_sparse",
        "next_command": commands["offline"], "next_command_online": commands.get("online", ""),
        "stages": {k: str(v) for k, v in dirs.items()},
    })
    print(f"expert set {entry.path}: {int(metrics['data']['episodes'])} episodes "
          f"({int(metrics['data']['annotated'])} annotated); policy {dirs['policy']}; "
          f"reward model {dirs['reward']}; labels {labels}")
    print("next (configs/raql.py:offline):\n  " + commands["offline"])
    if "online" in commands:
        print("or online (the reward model in the loop):\n  " + commands["online"])
    return {f"{stage}/{k}": v for stage in STAGES for k, v in metrics[stage].items()}
