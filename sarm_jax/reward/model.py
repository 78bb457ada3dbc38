"""A reward model's definition: config, protocols, priors and text table, and its learner.

`RewardModel` holds what a trained model needs besides its parameters (no data), so a
checkpoint rebuilds it for labelling and evaluation on any machine (`from_checkpoint`).  How
the learner runs is decided per backend, not configured: on GPUs the model computes in
bfloat16 (`model.dtype` "auto"), SARM's two backbones run fused with packed storage, the large
matrices' gradients and AdamW's first moment are bfloat16; on the CPU everything is float32
and per tensor.  The arithmetic is the same either way, and checkpoints are per tensor.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from sarm_jax.checkpoints import METADATA, Checkpointer, stored_metadata
from sarm_jax.configlib import ConfigError
from sarm_jax.data.sampling import WindowSpec
from sarm_jax.models.param_storage import as_layout, as_tree_layout
from sarm_jax.models.precision import compute_dtype
from sarm_jax.reward.data import PROTOCOL_ORDER
from sarm_jax.reward.sarm import ENV_STATE_ENCODER
from sarm_jax.reward.sarm_learner import SARMLearner, make_optimizer, pad_priors

# Written into every checkpoint's metadata; bumped when a checkpoint of the previous format
# would load into a different function.  1: attention biases on q, k and v; 2: on q alone;
# 3: slot-causal attention (`sarm_jax.models.transformer.slot_causal_mask`).
CHECKPOINT_FORMAT = 3

# Fields added to the reward config after checkpoints of the current format were written, each
# with what a stored config without it meant: the behaviour of the code before the field.  Only
# the sections a stored config is read back for (model, data, train) need them.
ADDED_FIELDS = {
    "data.device_memory_fraction": 0.0,  # the stores stayed on the host
    "data.single_stage": False,
    "model.ema_decay": 0.0,  # no EMA: the raw parameters were served
    "train.random_shift": 0,
    "train.resume": True,
}


def stored_reward_metadata(directory) -> dict | None:
    """`checkpoints.stored_metadata` of a reward model's checkpoint directory, its config given
    each `ADDED_FIELDS` field it lacks, so readers of a stored config read every field directly."""
    meta = stored_metadata(directory)
    if meta is None or "config" not in meta:
        return meta
    for key, value in ADDED_FIELDS.items():
        *sections, field = key.split(".")
        node = meta["config"]
        for section in sections:
            node = node.setdefault(section, {})
        node.setdefault(field, value)
    return meta


def on_gpu() -> bool:
    """Whether training takes the GPU path (fused backbones, packed storage): a small-batch
    step there is latency-bound, and these halve its kernel count."""
    return jax.default_backend() == "gpu"


def backbone_config(config, text_vocab: int) -> dict:
    """The backbone's fields (`reward.sarm.backbone_module`); the env_state encoder adds
    `env_hidden`, its embedding MLP's width (`encoder.hidden_dim`)."""
    m = config.model
    out = dict(
        d_model=m.d_model, num_layers=m.num_layers, num_heads=m.num_heads, mlp_dim=m.mlp_dim,
        dropout=m.dropout, encoder=config.encoder.kind, use_joint_state=bool(config.data.use_joint_state),
        text_vocab=text_vocab if config.encoder.kind != "clip" else 0, dtype=compute_dtype(m.dtype),
    )
    if config.encoder.kind == ENV_STATE_ENCODER:
        out["env_hidden"] = int(config.encoder.hidden_dim)
    return out


class RewardModel:
    """A reward model's definition: config, protocols, priors and text table (no data needed).

    Enough to rebuild the learner from a checkpoint (`from_checkpoint`) for labelling/evaluation.
    """

    def __init__(self, config, protocols: dict, proportions: dict, texts, spec: WindowSpec):
        self.config = config
        self.spec = spec
        self.texts = tuple(texts)
        self.protocols = tuple(p for p in PROTOCOL_ORDER if p in protocols)
        self.protocol_names = {p: tuple(protocols[p]) for p in self.protocols}
        self.proportions = {p: np.asarray(proportions[p], np.float32) for p in self.protocols}
        self.num_stages = [len(self.protocol_names[p]) for p in self.protocols]
        self.priors = pad_priors([self.proportions[p] for p in self.protocols])
        self.kind = config.model.kind

    def texts_for(self, tasks) -> tuple[str, ...]:
        """The model's text table, extended by tasks it never saw (a frozen text encoder embeds any)."""
        return self.texts + tuple(sorted(set(tasks) - set(self.texts)))

    def create_learner(self, example: dict, total_steps: int):
        t = self.config.train
        backbone = backbone_config(self.config, len(self.texts))
        bf16 = jnp.dtype(backbone["dtype"]) == jnp.bfloat16
        tx = make_optimizer(t.learning_rate, t.weight_decay, total_steps,
                            int(t.warmup_fraction * total_steps), t.grad_clip_norm,
                            mu_dtype=jnp.bfloat16 if bf16 else None)
        key = jax.random.PRNGKey(self.config.seed)
        m = self.config.model
        extra = {"ema_decay": float(m.ema_decay), "random_shift": int(t.random_shift)}
        if self.kind == "rewind":
            from sarm_jax.reward.rewind import ReWiNDLearner
            return ReWiNDLearner.create(key, example, backbone, tx, m.head_dim, m.head_layers, packed=on_gpu(),
                                        **extra)
        return SARMLearner.create(key, example, self.num_stages, self.priors, backbone, tx, m.head_dim,
                                  m.head_layers, m.stage_conditioning_gt_prob, fused=on_gpu(), **extra)

    def metadata(self, example: dict, total_steps: int) -> dict:
        return {
            "format": CHECKPOINT_FORMAT, "kind": self.kind, "protocols": {p: list(v) for p, v in self.protocol_names.items()},
            "proportions": {p: v.tolist() for p, v in self.proportions.items()},
            "texts": list(self.texts), "total_steps": int(total_steps),
            "example_shapes": {k: [list(np.shape(v)[1:]), str(np.asarray(v).dtype)] for k, v in example.items()
                               if k not in ("stage", "tau", "progress")},
            "config": self.config.to_dict(),
        }

    @classmethod
    def from_checkpoint(cls, directory, step: int | None = None):
        """(model, learner) restored from a training workdir's `checkpoints/` (or that directory)."""
        directory = checkpoint_directory(directory)
        meta = stored_reward_metadata(directory)
        check_format(meta, directory)
        ckpt = Checkpointer(directory)
        config = ml_collections.ConfigDict(meta["config"])
        model = cls(config, meta["protocols"], meta["proportions"], meta["texts"], WindowSpec.from_config(config.window))
        example = {k: np.zeros([1] + shape, dtype) for k, (shape, dtype) in meta["example_shapes"].items()}
        # The template gives the restore only its structure, shapes and dtypes, so it is traced,
        # not run: initialising parameters eagerly compiles every initializer op by op (seconds).
        abstract = jax.eval_shape(lambda e: model.create_learner(e, meta["total_steps"]), example)
        restored = ckpt.restore(jax.eval_shape(as_tree_layout, abstract), step)
        ckpt.close()
        return model, as_layout(jax.device_put(restored), abstract.layout)




def checkpoint_directory(path) -> Path:
    """The checkpoint directory of a reward-model training workdir `path` (or `path` itself when
    it is that directory); raises `ConfigError` naming `path` unless it holds a finished
    checkpoint.  Reads only: `Checkpointer` would create a mistyped path as an empty directory."""
    path = Path(path).expanduser()
    directory = path / "checkpoints" if (path / "checkpoints").is_dir() else path
    expected = "expected a reward-model training workdir or its checkpoints/ directory"
    if not path.exists():
        raise ConfigError(f"{path}: no such directory; {expected}")
    if not path.is_dir():
        raise ConfigError(f"{path}: not a directory; {expected}")
    meta = stored_metadata(directory)
    if meta is None:
        raise ConfigError(f"{path}: holds no finished reward-model checkpoint (no {METADATA} beside a saved "
                          f"step); {expected}")
    if meta.get("kind", "sarm") not in ("sarm", "rewind"):
        raise ConfigError(f"{path}: a {meta['kind']!r} checkpoint; {expected}")
    return directory


def check_format(meta: dict, directory) -> None:
    """Refuses a checkpoint of another format, naming both versions."""
    # Checkpoints written before the field: format 2 if they had query-only biases.
    found = meta.get("format", 2 if meta.get("config", {}).get("model", {}).get("attention_biases") == "q" else 1)
    if found != CHECKPOINT_FORMAT:
        raise ConfigError(f"{directory}: reward-model checkpoint format {found}, but this version reads format "
                          f"{CHECKPOINT_FORMAT} only (format 3: slot-causal attention, each frame slot sees the text "
                          "and the slots at or before it; format 2: bidirectional attention over slots; format 1: "
                          "bidirectional, with attention biases on queries, keys and values); train the model again")
