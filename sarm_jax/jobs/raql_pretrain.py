"""Job: RA-QL's `:pretrain` protocol: the stages of configs/raql.py:pretrain, in order, each run
as given (`launcher.run_stage`: resumable and skipped when done).

Under <workdir>/, each stage's relative paths under its own directory:
  data/<set>/          the expert set (`stages.data`: `lift_rl_demos` of
                       configs/make_sim_dataset.py:cube_lift: 300 expert demonstrations, the first
                       100 annotated under the sparse and dense protocols), and only that set,
                       written by the make_sim_dataset job (data/metrics.json marks it done);
  policy/              BC pre-training of the diffusion transformer policy on the whole expert
                       set (`stages.policy`: configs/policy_sim.py, `model.kind="transformer"`,
                       `mode="bc"`); its `data.path` names the expert set for the other stages;
  reward_<rm>/         the reward model (`stages.reward_<rm>`: configs/sim_sarm.py's
                       `state` variant: encoder kind "env_state", so that the same model also
                       scores MJX worlds in the loop, sarm_jax/rl/inloop_reward.py) trained on the
                       annotated episodes of the expert set: one dataset entry whose `protocol`
                       is empty, so both annotation protocols train the model's twin heads;
                       episodes without annotations carry no labels and are not trained on
                       (`sarm_jax.data.labels.build_labels`), and the set's deterministic 10 %
                       hold-out of the annotated episodes is the Demo MSE hold-out;
  label_<rm>/          whole-dataset labelling of the expert set by that model
                       (`stages.label_<rm>`: configs/label_progress.py): the labels land in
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

from sarm_jax.configlib import ConfigError
from sarm_jax.fileio import atomic_write_json, atomic_write_text, under
from sarm_jax.launcher import run_stage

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


def reward_model(stages) -> str:
    """The reward model the stages train and label with: "sarm" or "rewind" (of `reward_<rm>`)."""
    kinds = [k[len("reward_"):] for k in stages.keys() if k.startswith("reward_")]
    if len(kinds) != 1 or kinds[0] not in ("sarm", "rewind") or f"label_{kinds[0]}" not in stages:
        raise ConfigError(f"stages must hold one reward_<rm> and its label_<rm> stage (rm: sarm or rewind), "
                          f"got {sorted(stages.keys())}")
    return kinds[0]


def labels_path(rm: str, dataset: Path) -> Path:
    return dataset / "progress" / f"{rm}.npz"


def next_commands(config, root: Path, dataset: Path, rm: str, reward_dir: Path) -> dict[str, str]:
    """The follow-up launch commands: "offline" (always) and "online" (a reward model that reads
    simulator state can score the online worlds), each `python launch.py ...` from the repo root."""
    n = config.next
    common = [f"--config.pretrained={root / 'policy'}", f"--config.data.path={dataset}",
              f"--config.data.labels={labels_path(rm, dataset)}"]
    if rm == "rewind":
        common.append("--config.data.label_key=progress")
    common += [f"--config.{k}={v}" for k, v in flat(n.overrides).items()]
    out = {"offline": ["python", "launch.py", f"--config={n.config}:offline",
                       f"--workdir={root / n.workdir}", *common]}
    rconf = json.loads((reward_dir / "config.json").read_text())
    if rconf["encoder"]["kind"] == "env_state":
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
    stages = config.stages
    rm = reward_model(stages)
    dirs = {"data": root / "data", "policy": root / "policy", "reward": root / f"reward_{rm}",
            "labels": root / f"label_{rm}"}
    dataset = under(dirs["policy"], stages.policy.data.path)
    metrics: dict[str, dict] = {}
    generated = run_stage(stages.data, dirs["data"])
    metrics["data"] = {**data_summary(dataset), **generated}
    metrics["policy"] = run_stage(stages.policy, dirs["policy"])
    metrics["reward"] = run_stage(stages[f"reward_{rm}"], dirs["reward"])
    metrics["labels"] = run_stage(stages[f"label_{rm}"], dirs["labels"])
    labels = labels_path(rm, dataset)
    commands = next_commands(config, root, dataset, rm, dirs["reward"])
    atomic_write_text(root / "next_command.txt", commands["offline"] + "\n")
    if "online" in commands:
        atomic_write_text(root / "next_command_online.txt", commands["online"] + "\n")
    atomic_write_json(root / "outputs.json", {
        "dataset": str(dataset), "policy": str(dirs["policy"]), "reward_model": str(dirs["reward"]),
        "labels": str(labels), "label_key": "progress" if rm == "rewind" else "progress_sparse",
        "next_command": commands["offline"], "next_command_online": commands.get("online", ""),
        "stages": {k: str(v) for k, v in dirs.items()},
    })
    print(f"expert set {dataset}: {int(metrics['data']['episodes'])} episodes "
          f"({int(metrics['data']['annotated'])} annotated); policy {dirs['policy']}; "
          f"reward model {dirs['reward']}; labels {labels}")
    print("next (configs/raql.py:offline):\n  " + commands["offline"])
    if "online" in commands:
        print("or online (the reward model in the loop):\n  " + commands["online"])
    return {f"{stage}/{k}": v for stage in STAGES for k, v in metrics[stage].items()}
