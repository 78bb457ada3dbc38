"""Orbax checkpoints behind one small interface: save every N steps, resume from the latest.

Only the pytree part of a learner (a `flax.struct.PyTreeNode`: step, params, optimizer state,
PRNG key, priors) is saved; the static part (model definitions, optimizer) comes from the
config, so restoring needs a freshly created learner as the template.  JSON metadata that
people and the labelling job read (protocols, priors, texts, config) is saved beside it.

Learners that store their parameters as one flat vector (`models/param_storage.py`) are saved
per tensor, so a checkpoint written on a GPU (flat) restores on the CPU (per tensor) and back.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp

from sarm_jax.fileio import atomic_write_json
from sarm_jax.models.param_storage import as_layout, as_tree_layout

METADATA = "model_metadata.json"


class Checkpointer:
    def __init__(self, directory: str | Path, max_to_keep: int = 3):
        self.directory = Path(directory).absolute()
        self.directory.mkdir(parents=True, exist_ok=True)
        self._manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True,
                                                 enable_async_checkpointing=False),
        )

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def save(self, step: int, state: Any) -> None:
        self._manager.save(int(step), args=ocp.args.StandardSave(as_tree_layout(state)), force=True)
        self._manager.wait_until_finished()

    def restore(self, template: Any, step: int | None = None) -> Any:
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, as_tree_layout(template))
        restored = self._manager.restore(step, args=ocp.args.StandardRestore(abstract))
        return as_layout(restored, getattr(template, "layout", None))

    def save_metadata(self, metadata: dict) -> None:
        atomic_write_json(self.directory / METADATA, metadata)

    def load_metadata(self) -> dict:
        path = self.directory / METADATA
        if not path.exists():
            raise FileNotFoundError(f"{path} is missing: not a reward-model checkpoint directory")
        return json.loads(path.read_text())

    def close(self) -> None:
        self._manager.close()


def stored_metadata(directory: str | Path) -> dict | None:
    """The metadata of the checkpoints in `directory`, or None when it holds no finished
    checkpoint (or no metadata), so there is nothing to resume.  Reads only: creates nothing."""
    directory = Path(directory)
    path = directory / METADATA
    if not path.exists() or not ocp.utils.checkpoint_steps(directory):
        return None
    return json.loads(path.read_text())
