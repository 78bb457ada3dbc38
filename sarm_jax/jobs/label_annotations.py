"""Job: subtask annotations -> temporal priors, frame-wise progress labels and sample windows.

Reads a JSON Lines annotation file (`sarm_jax.data.labels.read_annotation_records`), or, when
`config.synthetic.enabled`, first writes one of synthetic episodes, then validates every
episode under each protocol, estimates the priors (Eq. 1), labels every frame (Eq. 2) and
draws a batch of training windows.  Writes into the workdir:

  annotations.jsonl          the input (synthetic mode only)
  labels.npz                 stage/tau/progress of every frame of every kept episode
  label_summary.json, .txt   kept/discarded counts with reasons, priors per protocol
  progress_<episode>.png     label curves of a few episodes, subtasks shaded
  window_example.png         one sampled window: start frame, observation steps, rewinds
  sample_batch.npz           a sampled training batch (indices, masks, targets)
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from sarm_jax import plotting
from sarm_jax.data import labels as labels_lib
from sarm_jax.data.sampling import WindowSampler, WindowSpec
from sarm_jax.data.synthetic import synthetic_records
from sarm_jax.fileio import atomic_write_bytes, atomic_write_json, atomic_write_text


def _records(config, workdir: Path) -> list[dict]:
    if config.synthetic.enabled:
        records = []
        for name, section in config.synthetic.protocols.items():
            records += synthetic_records(
                section.num_episodes, config.protocols[name], section.portions, protocol_name=name,
                task=config.synthetic.task, fps=config.fps, mean_seconds=config.synthetic.mean_seconds,
                defect_rate=config.synthetic.defect_rate, seed=config.seed + len(records),
            )
        labels_lib.write_annotation_records(workdir / "annotations.jsonl", records)
        return labels_lib.read_annotation_records(workdir / "annotations.jsonl")
    if not config.annotations:
        raise labels_lib.ann.AnnotationError(
            "config.annotations is empty: give a JSON Lines annotation file or set config.synthetic.enabled=True"
        )
    return labels_lib.read_annotation_records(Path(config.annotations).expanduser())


def run(config, workdir: str) -> dict[str, float]:
    workdir = Path(workdir)
    records = _records(config, workdir)
    label_set = labels_lib.build_labels(records, {k: tuple(v) for k, v in config.protocols.items()})
    # The batch is drawn before any output is written, so bad window settings leave none behind.
    spec = WindowSpec.from_config(config.window)
    sampler = WindowSampler(label_set.episodes, spec, seed=config.seed, protocols=tuple(config.protocols.keys()))
    batch = sampler.sample(0, config.batch_size)
    report = label_set.report()
    print(report)
    atomic_write_text(workdir / "label_summary.txt", report + "\n")
    atomic_write_json(workdir / "label_summary.json", {
        "summaries": {k: s.to_dict() for k, s in label_set.summaries.items()},
        "proportions": {k: p.tolist() for k, p in label_set.proportions.items()},
        "protocols": {k: list(v) for k, v in label_set.protocols.items()},
    })
    labels_lib.save_labels(workdir / "labels.npz", label_set)

    by_id = {r["episode_id"]: r for r in records}
    for ep in label_set.episodes[: config.num_plots]:
        plotting.plot_progress(
            workdir / f"progress_{ep.episode_id}.png", {"label": ep.progress},
            f"{ep.episode_id} ({ep.protocol}): {ep.task}", config.fps,
            boundaries=sorted(by_id[ep.episode_id]["annotations"][ep.protocol], key=lambda s: s.start),
        )

    buf = io.BytesIO()
    np.savez(buf, **batch)
    atomic_write_bytes(workdir / "sample_batch.npz", buf.getvalue())
    # Show a window that has rewind slots, the part most implementations get wrong.
    b = int(np.argmax(batch["rewind_count"] * (~batch["perturbed"]) + (~batch["perturbed"])))
    ep = label_set.episodes[batch["episode"][b]]
    plotting.plot_window(
        workdir / "window_example.png", ep.progress, batch["indices"][b], batch["mask"][b],
        batch["progress"][b], spec.observation_steps,
        f"{ep.episode_id}: window at frame {batch['frame'][b]} "
        f"(N={spec.observation_steps}, gap={spec.frame_gap}, {batch['rewind_count'][b]} rewind)",
    )

    metrics: dict[str, float] = {"frames_labelled": float(sum(e.num_frames for e in label_set.episodes))}
    for name, summary in label_set.summaries.items():
        metrics[f"{name}_kept"] = summary.kept
        metrics[f"{name}_not_kept"] = summary.total - summary.kept
        if name in label_set.proportions and name in config.reference_proportions:
            ref = np.asarray(config.reference_proportions[name])
            metrics[f"{name}_prior_max_abs_dev_from_reference"] = float(np.abs(label_set.proportions[name] - ref).max())
    metrics["batch_rewind_fraction"] = float((batch["rewind_count"] > 0).mean())
    metrics["batch_perturbed_fraction"] = float(batch["perturbed"].mean())
    return metrics
