"""CLIP image and text towers in flax.linen, loaded from a local Hugging Face checkpoint.

SARM's frozen encoder (paper: CLIP ViT-B/32, 512-d outputs).  Everything here is local:
`load_encoder(path)` reads a checkpoint directory laid out as published for
`openai/clip-vit-base-patch32` (`config.json`, `model.safetensors`, optionally
`preprocessor_config.json`, `vocab.json` + `merges.txt` or `tokenizer.json`) and never downloads.

Pieces, each usable alone:
- `CLIPSpec` / `vit_b32_config()`: the architecture, from any `transformers.CLIPConfig`.
- `CLIPModel`: the flax module (`encode_image` on normalised NHWC pixels, `encode_text` on
  token ids), fp32 params with a separate compute dtype (bf16 on GPU).
- `ImagePreprocess` / `preprocess_images`: `CLIPImageProcessor` in JAX on uint8 [B, H, W, 3]
  batches.  The resize reproduces Pillow's fixed-point two-pass resampling (which is what the
  processor runs) in int32 arithmetic, so the output matches the processor bit for bit on
  uint8 input, not just approximately.
- `load_tokenizer` / `tokenize`: `transformers`' CLIP tokenizer from local files, padded to a
  fixed length so the text tower compiles once.
- `CLIPEncoder`: the loaded bundle with jitted `encode_images` / `encode_texts` and a
  `fingerprint()` that the frozen-embedding cache uses to detect stale caches.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import re
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

DEFAULT_NAME = "clip-vit-base-patch32"
OPENAI_CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
OPENAI_CLIP_STD = (0.26862954, 0.26130258, 0.27577711)

CONFIG_FILE = "config.json"
SAFETENSORS_FILE = "model.safetensors"
TORCH_FILE = "pytorch_model.bin"
PREPROCESSOR_FILE = "preprocessor_config.json"
TOKENIZER_FILES = ("vocab.json", "merges.txt")
TOKENIZER_JSON = "tokenizer.json"

class CLIPError(ValueError):
    """A CLIP checkpoint, tokenizer, config or input is missing or malformed."""


# --------------------------------------------------------------------------------------------
# Architecture


@dataclasses.dataclass(frozen=True)
class TowerSpec:
    """One transformer tower.  Vision-only and text-only fields are 0 on the other tower."""

    hidden_size: int
    intermediate_size: int
    num_layers: int
    num_heads: int
    layer_norm_eps: float
    hidden_act: str
    image_size: int = 0
    patch_size: int = 0
    num_channels: int = 0
    vocab_size: int = 0
    max_position_embeddings: int = 0
    eos_token_id: int = 0


@dataclasses.dataclass(frozen=True)
class CLIPSpec:
    """Hashable architecture of a CLIP model (the part of a `CLIPConfig` the weights depend on)."""

    vision: TowerSpec
    text: TowerSpec
    projection_dim: int

    @classmethod
    def from_hf(cls, config: Any) -> "CLIPSpec":
        """From a `transformers.CLIPConfig` or its `to_dict()` / config.json contents."""
        d = config.to_dict() if hasattr(config, "to_dict") else dict(config)
        if d.get("model_type", "clip") != "clip":
            raise CLIPError(
                f"expected a full CLIP config (model_type 'clip' with text_config and vision_config),"
                f" got model_type {d.get('model_type')!r}"
            )
        v = d.get("vision_config") or {}
        t = d.get("text_config") or {}
        defaults = _hf_defaults()
        vd, td = {**defaults["vision_config"], **v}, {**defaults["text_config"], **t}
        try:
            vision = TowerSpec(
                hidden_size=int(vd["hidden_size"]),
                intermediate_size=int(vd["intermediate_size"]),
                num_layers=int(vd["num_hidden_layers"]),
                num_heads=int(vd["num_attention_heads"]),
                layer_norm_eps=float(vd["layer_norm_eps"]),
                hidden_act=str(vd["hidden_act"]),
                image_size=int(vd["image_size"]),
                patch_size=int(vd["patch_size"]),
                num_channels=int(vd["num_channels"]),
            )
            text = TowerSpec(
                hidden_size=int(td["hidden_size"]),
                intermediate_size=int(td["intermediate_size"]),
                num_layers=int(td["num_hidden_layers"]),
                num_heads=int(td["num_attention_heads"]),
                layer_norm_eps=float(td["layer_norm_eps"]),
                hidden_act=str(td["hidden_act"]),
                vocab_size=int(td["vocab_size"]),
                max_position_embeddings=int(td["max_position_embeddings"]),
                eos_token_id=int(td["eos_token_id"]),
            )
            spec = cls(vision=vision, text=text, projection_dim=int(d.get("projection_dim", 512)))
        except (KeyError, TypeError, ValueError) as e:
            raise CLIPError(f"CLIP config is missing or has a malformed field: {e!r}") from e
        spec.validate()
        return spec

    def validate(self) -> None:
        for name, t in (("vision_config", self.vision), ("text_config", self.text)):
            if t.hidden_size % t.num_heads:
                raise CLIPError(
                    f"{name}: hidden_size {t.hidden_size} is not divisible by"
                    f" num_attention_heads {t.num_heads}"
                )
            _activation(t.hidden_act)  # raises on an unknown activation
        v = self.vision
        if v.image_size % v.patch_size:
            raise CLIPError(f"vision_config: image_size {v.image_size} is not a multiple of patch_size {v.patch_size}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @property
    def num_patches(self) -> int:
        return (self.vision.image_size // self.vision.patch_size) ** 2


@functools.lru_cache(maxsize=1)
def _hf_defaults() -> dict:
    """transformers' CLIPConfig defaults, for config.json files that omit a field."""
    from transformers import CLIPConfig

    d = CLIPConfig().to_dict()
    return {"vision_config": d["vision_config"], "text_config": d["text_config"]}


def vit_b32_config():
    """`transformers.CLIPConfig` of openai/clip-vit-base-patch32, built offline from its numbers.

    Token ids follow the published config.json (bos 0, eos 2, pad 1): eos 2 selects
    transformers' legacy pooling (argmax of the ids, i.e. the first `<|endoftext|>`, id 49407).
    """
    from transformers import CLIPConfig

    text = dict(
        vocab_size=49408, hidden_size=512, intermediate_size=2048, num_hidden_layers=12,
        num_attention_heads=8, max_position_embeddings=77, hidden_act="quick_gelu",
        layer_norm_eps=1e-5, projection_dim=512, bos_token_id=0, eos_token_id=2, pad_token_id=1,
    )
    vision = dict(
        hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12,
        image_size=224, patch_size=32, num_channels=3, hidden_act="quick_gelu",
        layer_norm_eps=1e-5, projection_dim=512,
    )
    return CLIPConfig(text_config=text, vision_config=vision, projection_dim=512, logit_scale_init_value=2.6592)


def _activation(name: str) -> Callable[[jax.Array], jax.Array]:
    acts = {
        "quick_gelu": lambda x: x * jax.nn.sigmoid(1.702 * x),
        "gelu": lambda x: jax.nn.gelu(x, approximate=False),
        "gelu_new": lambda x: jax.nn.gelu(x, approximate=True),
        "gelu_pytorch_tanh": lambda x: jax.nn.gelu(x, approximate=True),
        "gelu_fast": lambda x: jax.nn.gelu(x, approximate=True),
        "relu": jax.nn.relu,
        "silu": jax.nn.silu,
        "swish": jax.nn.silu,
    }
    if name not in acts:
        raise CLIPError(f"unsupported hidden_act {name!r}; supported: {sorted(acts)}")
    return acts[name]


# --------------------------------------------------------------------------------------------
# Flax modules.  Parameter names follow transformers' CLIPModel so the converter is a rename;
# q/k/v are stored fused ("qkv") because one [D, 3D] matmul is faster than three [D, D] ones.


def _layer_norm(eps: float, dtype, name: str) -> nn.LayerNorm:
    # Exact (two-pass) variance: CLIP's residual stream has a few very large channels.
    return nn.LayerNorm(epsilon=eps, dtype=dtype, param_dtype=jnp.float32, use_fast_variance=False, name=name)


class Attention(nn.Module):
    num_heads: int
    causal: bool
    dtype: Any

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        b, t, d = x.shape
        head = d // self.num_heads
        qkv = nn.Dense(3 * d, dtype=self.dtype, param_dtype=jnp.float32, name="qkv")(x)
        q, k, v = jnp.split(qkv.reshape(b, t, 3 * self.num_heads, head), 3, axis=2)
        # XLA's attention, the path the labelling figures were measured with (RESULTS.md).
        out = jax.nn.dot_product_attention(q, k, v, is_causal=self.causal, implementation="xla")
        out = out.reshape(b, t, d)
        return nn.Dense(d, dtype=self.dtype, param_dtype=jnp.float32, name="out_proj")(out)


class EncoderLayer(nn.Module):
    spec: TowerSpec
    causal: bool
    dtype: Any

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        s = self.spec
        h = _layer_norm(s.layer_norm_eps, self.dtype, "layer_norm1")(x)
        x = x + Attention(s.num_heads, self.causal, self.dtype, name="self_attn")(h)
        h = _layer_norm(s.layer_norm_eps, self.dtype, "layer_norm2")(x)
        h = nn.Dense(s.intermediate_size, dtype=self.dtype, param_dtype=jnp.float32, name="fc1")(h)
        h = _activation(s.hidden_act)(h)
        h = nn.Dense(s.hidden_size, dtype=self.dtype, param_dtype=jnp.float32, name="fc2")(h)
        return x + h


class Encoder(nn.Module):
    spec: TowerSpec
    causal: bool
    dtype: Any

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for i in range(self.spec.num_layers):
            x = EncoderLayer(self.spec, self.causal, self.dtype, name=f"layers_{i}")(x)
        return x


class VisionTower(nn.Module):
    """ViT: patchify, [CLS] + positions, pre-LN, encoder, post-LN of [CLS]."""

    spec: TowerSpec
    dtype: Any

    @nn.compact
    def __call__(self, pixels: jax.Array) -> jax.Array:
        s = self.spec
        b, h, w, c = pixels.shape
        if (h, w, c) != (s.image_size, s.image_size, s.num_channels):
            raise CLIPError(
                f"vision tower expects pixels [B, {s.image_size}, {s.image_size}, {s.num_channels}],"
                f" got {tuple(pixels.shape)}"
            )
        p, g, d = s.patch_size, s.image_size // s.patch_size, s.hidden_size
        # A stride-p conv with a p x p kernel is a matmul over flattened (row, col, channel) patches.
        patches = pixels.astype(self.dtype).reshape(b, g, p, g, p, c).transpose(0, 1, 3, 2, 4, 5)
        patches = patches.reshape(b, g * g, p * p * c)
        init = nn.initializers.normal(0.02)
        kernel = self.param("patch_embedding", init, (p, p, c, d), jnp.float32)
        x = patches @ kernel.reshape(p * p * c, d).astype(self.dtype)
        cls = self.param("class_embedding", init, (d,), jnp.float32).astype(self.dtype)
        x = jnp.concatenate([jnp.broadcast_to(cls, (b, 1, d)), x], axis=1)
        x = x + self.param("position_embedding", init, (g * g + 1, d), jnp.float32).astype(self.dtype)
        x = _layer_norm(s.layer_norm_eps, self.dtype, "pre_layrnorm")(x)
        x = Encoder(s, causal=False, dtype=self.dtype, name="encoder")(x)
        return _layer_norm(s.layer_norm_eps, self.dtype, "post_layernorm")(x[:, 0])


class TextTower(nn.Module):
    """Causal transformer over token ids, pooled at the first end-of-text token."""

    spec: TowerSpec
    dtype: Any

    @nn.compact
    def __call__(self, input_ids: jax.Array) -> jax.Array:
        s = self.spec
        b, t = input_ids.shape
        if t > s.max_position_embeddings:
            raise CLIPError(f"text length {t} exceeds max_position_embeddings {s.max_position_embeddings}")
        init = nn.initializers.normal(0.02)
        tok = self.param("token_embedding", init, (s.vocab_size, s.hidden_size), jnp.float32)
        pos = self.param("position_embedding", init, (s.max_position_embeddings, s.hidden_size), jnp.float32)
        x = (jnp.take(tok, input_ids, axis=0) + pos[:t]).astype(self.dtype)
        # Right padding sits after the end-of-text token, and causal attention keeps it from
        # reaching the pooled position, so no padding mask is needed.
        x = Encoder(s, causal=True, dtype=self.dtype, name="encoder")(x)
        x = _layer_norm(s.layer_norm_eps, self.dtype, "final_layer_norm")(x)
        if s.eos_token_id == 2:
            # transformers' legacy rule for old configs (openai's says eos=2): end-of-text is
            # the largest id in the vocabulary, so pool at the argmax.
            eos = jnp.argmax(input_ids, axis=-1)
        else:
            eos = jnp.argmax(input_ids == s.eos_token_id, axis=-1)
        return x[jnp.arange(b), eos]


class CLIPModel(nn.Module):
    """Both towers and their projections.  Params fp32; `dtype` is the compute dtype."""

    spec: CLIPSpec
    dtype: Any = jnp.float32

    def setup(self):
        self.vision_model = VisionTower(self.spec.vision, self.dtype)
        self.text_model = TextTower(self.spec.text, self.dtype)
        dense = functools.partial(nn.Dense, self.spec.projection_dim, use_bias=False, dtype=self.dtype,
                                  param_dtype=jnp.float32)
        self.visual_projection = dense()
        self.text_projection = dense()

    def encode_image(self, pixels: jax.Array, normalize: bool = False) -> jax.Array:
        """Normalised pixels [B, S, S, C] (as `preprocess_images` returns) -> float32 [B, P]."""
        out = self.visual_projection(self.vision_model(pixels)).astype(jnp.float32)
        return _l2_normalize(out) if normalize else out

    def encode_text(self, input_ids: jax.Array, normalize: bool = False) -> jax.Array:
        """Token ids [B, L] (each row holding an end-of-text token) -> float32 [B, P]."""
        out = self.text_projection(self.text_model(input_ids)).astype(jnp.float32)
        return _l2_normalize(out) if normalize else out

    def __call__(self, pixels: jax.Array, input_ids: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self.encode_image(pixels), self.encode_text(input_ids)


def _l2_normalize(x: jax.Array) -> jax.Array:
    return x / jnp.linalg.norm(x, axis=-1, keepdims=True)


def init_params(spec: CLIPSpec, seed: int = 0, towers: str = "both") -> dict:
    """Random fp32 params (for timing and tests).  towers: 'both', 'image' or 'text'."""
    model = CLIPModel(spec)
    key = jax.random.PRNGKey(seed)
    s = spec.vision.image_size
    pixels = jnp.zeros((1, s, s, spec.vision.num_channels), jnp.float32)
    ids = jnp.zeros((1, min(8, spec.text.max_position_embeddings)), jnp.int32)
    if towers == "both":
        return model.init(key, pixels, ids)["params"]
    if towers == "image":
        return model.init(key, pixels, method=CLIPModel.encode_image)["params"]
    if towers == "text":
        return model.init(key, ids, method=CLIPModel.encode_text)["params"]
    raise CLIPError(f"towers must be 'both', 'image' or 'text', got {towers!r}")


# --------------------------------------------------------------------------------------------
# Image preprocessing (CLIPImageProcessor in JAX)

_PIL_PRECISION_BITS = 22  # Pillow's fixed-point coefficient precision for 8-bit images


def _bicubic(x: float) -> float:
    a = -0.5  # Pillow's bicubic
    x = abs(x)
    if x < 1.0:
        return ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    if x < 2.0:
        return (((x - 5.0) * x + 8.0) * x - 4.0) * a
    return 0.0


def _bilinear(x: float) -> float:
    x = abs(x)
    return 1.0 - x if x < 1.0 else 0.0


def _sinc(x: float) -> float:
    if x == 0.0:
        return 1.0
    x *= math.pi
    return math.sin(x) / x


def _lanczos(x: float) -> float:
    return _sinc(x) * _sinc(x / 3.0) if -3.0 <= x < 3.0 else 0.0


# PIL resampling codes as stored in preprocessor_config.json ("resample": 3 is bicubic).
_FILTERS = {1: ("lanczos", _lanczos, 3.0), 2: ("bilinear", _bilinear, 1.0), 3: ("bicubic", _bicubic, 2.0)}


@functools.lru_cache(maxsize=256)
def _resample_coeffs(in_size: int, out_size: int, resample: int) -> tuple[np.ndarray, np.ndarray]:
    """Pillow's `precompute_coeffs` + `normalize_coeffs_8bpc`: per output pixel, input indices
    [out, K] and int32 weights [out, K] in units of 2**-22 (unused taps have weight 0)."""
    _, filt, support0 = _FILTERS[resample]
    scale = in_size / out_size
    filterscale = max(scale, 1.0)
    support = support0 * filterscale
    ksize = int(math.ceil(support)) * 2 + 1
    idx = np.zeros((out_size, ksize), np.int32)
    wts = np.zeros((out_size, ksize), np.int64)
    used = 1
    for xx in range(out_size):
        center = (xx + 0.5) * scale
        xmin = max(int(center - support + 0.5), 0)
        count = min(int(center + support + 0.5), in_size) - xmin
        k = [filt((x + xmin - center + 0.5) / filterscale) for x in range(count)]
        total = sum(k)
        k = [v / total if total != 0.0 else v for v in k]
        one = 1 << _PIL_PRECISION_BITS
        idx[xx, :] = xmin
        idx[xx, :count] = np.arange(xmin, xmin + count)
        wts[xx, :count] = [int(-0.5 + v * one) if v < 0 else int(0.5 + v * one) for v in k]
        used = max(used, count)
    return idx[:, :used], wts[:, :used].astype(np.int32)


@dataclasses.dataclass(frozen=True)
class ImagePreprocess:
    """The settings of `CLIPImageProcessor` that change pixels; defaults are CLIP's.

    Resize: `shortest_edge` keeps the aspect ratio (long side = int(edge * long / short), as
    transformers computes it); otherwise `height` x `width`.  Center crop pads with zeros when
    the resized image is smaller than the crop, like transformers.
    """

    do_resize: bool = True
    shortest_edge: int | None = 224
    height: int | None = None
    width: int | None = None
    resample: int = 3
    do_center_crop: bool = True
    crop_height: int = 224
    crop_width: int = 224
    do_rescale: bool = True
    rescale_factor: float = 1.0 / 255.0
    do_normalize: bool = True
    image_mean: tuple[float, ...] = OPENAI_CLIP_MEAN
    image_std: tuple[float, ...] = OPENAI_CLIP_STD

    def __post_init__(self):
        if self.do_resize:
            if self.resample not in _FILTERS:
                names = {k: v[0] for k, v in _FILTERS.items()}
                raise CLIPError(f"unsupported resample {self.resample!r}; supported PIL codes: {names}")
            if self.shortest_edge is None and (self.height is None or self.width is None):
                raise CLIPError("resize needs shortest_edge or both height and width")
        if len(self.image_mean) != len(self.image_std):
            raise CLIPError(f"image_mean {self.image_mean} and image_std {self.image_std} differ in length")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "preprocessor config") -> "ImagePreprocess":
        """From preprocessor_config.json contents (old int sizes and new dict sizes)."""
        kw: dict[str, Any] = {}
        try:
            for key in ("do_resize", "do_center_crop", "do_rescale", "do_normalize"):
                if key in d:
                    kw[key] = bool(d[key])
            if "rescale_factor" in d:
                kw["rescale_factor"] = float(d["rescale_factor"])
            if "resample" in d:
                kw["resample"] = int(d["resample"])
            for key in ("image_mean", "image_std"):
                if key in d:
                    v = d[key]
                    kw[key] = tuple(float(x) for x in (v if isinstance(v, (list, tuple)) else [v] * 3))
            size = d.get("size")
            if isinstance(size, (int, float)):
                # CLIPImageProcessor uses default_to_square=False: an int is the shortest edge.
                kw.update(shortest_edge=int(size), height=None, width=None)
            elif isinstance(size, Mapping):
                if "longest_edge" in size or "max_height" in size:
                    raise CLIPError(f"{source}: size {dict(size)} (longest_edge / max sizes) is not supported")
                if "shortest_edge" in size:
                    kw.update(shortest_edge=int(size["shortest_edge"]), height=None, width=None)
                elif "height" in size and "width" in size:
                    kw.update(shortest_edge=None, height=int(size["height"]), width=int(size["width"]))
                else:
                    raise CLIPError(f"{source}: size {dict(size)} has neither shortest_edge nor height/width")
            crop = d.get("crop_size")
            if isinstance(crop, (int, float)):
                kw.update(crop_height=int(crop), crop_width=int(crop))
            elif isinstance(crop, Mapping):
                kw.update(crop_height=int(crop["height"]), crop_width=int(crop["width"]))
        except (KeyError, TypeError, ValueError) as e:
            if isinstance(e, CLIPError):
                raise
            raise CLIPError(f"{source}: malformed field: {e!r}") from e
        return cls(**kw)

    @classmethod
    def for_image_size(cls, size: int) -> "ImagePreprocess":
        """CLIP's defaults with the shortest edge and the crop set to `size`."""
        return cls(shortest_edge=int(size), crop_height=int(size), crop_width=int(size))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def resized_size(self, h: int, w: int) -> tuple[int, int]:
        if not self.do_resize:
            return h, w
        if self.shortest_edge is None:
            return int(self.height), int(self.width)
        e = int(self.shortest_edge)
        return (e, int(e * w / h)) if h <= w else (int(e * h / w), e)

    def output_size(self, h: int, w: int) -> tuple[int, int]:
        if self.do_center_crop:
            return self.crop_height, self.crop_width
        return self.resized_size(h, w)


@functools.lru_cache(maxsize=256)
def _value_table(cfg: ImagePreprocess, channels: int) -> np.ndarray:
    """float32 [256, C]: the rescaled+normalised value of each uint8 level, computed with the
    processor's own numpy operations (float64 rescale, then float32 normalise)."""
    v = np.arange(256, dtype=np.float64)[:, None] * np.ones((1, channels))
    v = (v * cfg.rescale_factor).astype(np.float32) if cfg.do_rescale else v.astype(np.float32)
    if cfg.do_normalize:
        if len(cfg.image_mean) != channels:
            raise CLIPError(f"image_mean has {len(cfg.image_mean)} channels, images have {channels}")
        v = (v - np.asarray(cfg.image_mean, np.float32)) / np.asarray(cfg.image_std, np.float32)
    return v.astype(np.float32)


def _resample_axis(x: jax.Array, axis: int, idx: np.ndarray, wts: np.ndarray) -> jax.Array:
    """One Pillow pass along `axis` of an int32 image: round-half-up of the fixed-point sum,
    clipped to [0, 255] (Pillow keeps the intermediate image in uint8)."""
    shape = [1] * x.ndim
    shape[axis] = idx.shape[0]
    acc = jnp.full((), 1 << (_PIL_PRECISION_BITS - 1), jnp.int32)
    for k in range(idx.shape[1]):
        acc = acc + jnp.take(x, idx[:, k], axis=axis) * jnp.asarray(wts[:, k]).reshape(shape)
    return jnp.clip(acc >> _PIL_PRECISION_BITS, 0, 255)


def _crop_axis(x: jax.Array, axis: int, in_size: int, resized: int, crop: int | None,
               resample: int | None) -> jax.Array:
    """Resize one axis to `resized` (None resample: no resize) and center-crop it to `crop`
    (zero-padding when smaller), computing only the output pixels that survive the crop."""
    crop = resized if crop is None else crop
    pad_before = pad_after = 0
    if resized >= crop:
        start, stop = (resized - crop) // 2, (resized - crop) // 2 + crop
    else:
        start, stop = 0, resized
        pad_before = math.ceil((crop - resized) / 2)
        pad_after = crop - resized - pad_before
    if resample is not None and resized != in_size:
        idx, wts = _resample_coeffs(in_size, resized, resample)
        x = _resample_axis(x, axis, idx[start:stop], wts[start:stop])
    else:
        x = jax.lax.slice_in_dim(x, start, stop, axis=axis)
    if pad_before or pad_after:
        pads = [(0, 0)] * x.ndim
        pads[axis] = (pad_before, pad_after)
        x = jnp.pad(x, pads)
    return x


def preprocess_images(images: jax.Array | np.ndarray, config: ImagePreprocess = ImagePreprocess(),
                      dtype: Any = jnp.float32) -> jax.Array:
    """uint8 [B, H, W, C] -> normalised pixels [B, crop_h, crop_w, C] in `dtype`, jittable.

    Equal to `CLIPImageProcessor` (its Pillow path) with the same settings: the resize is
    Pillow's separable fixed-point filter (horizontal pass, uint8 rounding, vertical pass),
    so resized pixels are identical, and the value mapping uses the processor's arithmetic.
    """
    if images.ndim != 4:
        raise CLIPError(f"expected images uint8 [B, H, W, C], got shape {tuple(images.shape)}")
    if images.dtype != jnp.uint8:
        raise CLIPError(f"expected uint8 images, got dtype {images.dtype}")
    _, h, w, c = images.shape
    rh, rw = config.resized_size(h, w)
    resample = config.resample if config.do_resize else None
    crop_h = config.crop_height if config.do_center_crop else None
    crop_w = config.crop_width if config.do_center_crop else None
    x = jnp.asarray(images)
    if (rh, rw) != (h, w) and resample is not None:
        x = x.astype(jnp.int32)
    # Horizontal first, as Pillow does; the order changes the uint8 rounding of the intermediate.
    x = _crop_axis(x, 2, w, rw, crop_w, resample)
    x = _crop_axis(x, 1, h, rh, crop_h, resample)
    table = jnp.asarray(_value_table(config, c))
    out = table[x.astype(jnp.int32), jnp.arange(c)]
    return out.astype(dtype)


# --------------------------------------------------------------------------------------------
# Checkpoint loading


def _missing_checkpoint(path: Path, what: str) -> CLIPError:
    return CLIPError(
        f"CLIP checkpoint {str(path)!r}: {what}. A local Hugging Face CLIP directory needs"
        f" {CONFIG_FILE} and {SAFETENSORS_FILE} (or {TORCH_FILE} with torch installed); optional"
        f" {PREPROCESSOR_FILE}, and {' + '.join(TOKENIZER_FILES)} or {TOKENIZER_JSON} for text."
        " Nothing is downloaded: copy the files of e.g. openai/clip-vit-base-patch32 there."
    )


def read_config(path: str | os.PathLike) -> CLIPSpec:
    path = Path(path)
    if not path.is_dir():
        raise _missing_checkpoint(path, "directory does not exist")
    f = path / CONFIG_FILE
    if not f.is_file():
        raise _missing_checkpoint(path, f"{CONFIG_FILE} is missing")
    try:
        d = json.loads(f.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CLIPError(f"{f}: cannot read JSON: {e}") from e
    try:
        return CLIPSpec.from_hf(d)
    except CLIPError as e:
        raise CLIPError(f"{f}: {e}") from e


def read_preprocess(path: str | os.PathLike, image_size: int | None = None) -> ImagePreprocess:
    """Settings from preprocessor_config.json when the directory has one, else CLIP's defaults
    (resized and cropped to `image_size` when given)."""
    f = Path(path) / PREPROCESSOR_FILE
    if not f.is_file():
        return ImagePreprocess.for_image_size(image_size) if image_size else ImagePreprocess()
    try:
        d = json.loads(f.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CLIPError(f"{f}: cannot read JSON: {e}") from e
    return ImagePreprocess.from_dict(d, source=str(f))


def read_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The torch-named tensors of a checkpoint directory as numpy arrays (no torch for safetensors)."""
    path = Path(path)
    if not path.is_dir():
        raise _missing_checkpoint(path, "directory does not exist")
    st = path / SAFETENSORS_FILE
    if st.is_file():
        from safetensors.numpy import load_file

        try:
            return dict(load_file(str(st)))
        except Exception as e:  # safetensors raises its own error types for corrupt files
            raise CLIPError(f"{st}: cannot read safetensors file: {e}") from e
    pt = path / TORCH_FILE
    if pt.is_file():
        try:
            import torch
        except ImportError as e:
            raise _missing_checkpoint(path, f"only {TORCH_FILE} is present and torch is not installed") from e
        state = torch.load(str(pt), map_location="cpu", weights_only=True)
        return {k: v.detach().float().numpy() for k, v in state.items()}
    raise _missing_checkpoint(path, f"{SAFETENSORS_FILE} is missing")


_IGNORED_KEYS = re.compile(r"(.*\.position_ids|logit_scale)$")


def convert_state_dict(state: Mapping[str, np.ndarray], spec: CLIPSpec, source: str = "checkpoint") -> dict:
    """transformers CLIPModel tensor names -> this module's fp32 param tree (numpy leaves).

    Fails on missing keys, unknown keys and shape mismatches, naming them.
    """
    state = {k[len("clip."):] if k.startswith("clip.") else k: v for k, v in state.items()}
    used: set[str] = set()

    def get(key: str) -> np.ndarray:
        if key not in state:
            raise CLIPError(f"{source}: tensor {key!r} is missing")
        used.add(key)
        return np.asarray(state[key], dtype=np.float32)

    def linear(prefix: str, bias: bool = True) -> dict:
        out = {"kernel": get(prefix + ".weight").T}
        if bias:
            out["bias"] = get(prefix + ".bias")
        return out

    def ln(prefix: str) -> dict:
        return {"scale": get(prefix + ".weight"), "bias": get(prefix + ".bias")}

    def encoder(prefix: str, n: int) -> dict:
        layers = {}
        for i in range(n):
            p = f"{prefix}.encoder.layers.{i}"
            q, k, v = (linear(f"{p}.self_attn.{x}_proj") for x in "qkv")
            layers[f"layers_{i}"] = {
                "layer_norm1": ln(f"{p}.layer_norm1"),
                "self_attn": {
                    "qkv": {
                        "kernel": np.concatenate([q["kernel"], k["kernel"], v["kernel"]], axis=1),
                        "bias": np.concatenate([q["bias"], k["bias"], v["bias"]]),
                    },
                    "out_proj": linear(f"{p}.self_attn.out_proj"),
                },
                "layer_norm2": ln(f"{p}.layer_norm2"),
                "fc1": linear(f"{p}.mlp.fc1"),
                "fc2": linear(f"{p}.mlp.fc2"),
            }
        return layers

    params = {
        "vision_model": {
            # torch conv weight [D, C, p, p] -> [p, p, C, D] to match the (row, col, channel) patches
            "patch_embedding": get("vision_model.embeddings.patch_embedding.weight").transpose(2, 3, 1, 0),
            "class_embedding": get("vision_model.embeddings.class_embedding"),
            "position_embedding": get("vision_model.embeddings.position_embedding.weight"),
            "pre_layrnorm": ln("vision_model.pre_layrnorm"),
            "encoder": encoder("vision_model", spec.vision.num_layers),
            "post_layernorm": ln("vision_model.post_layernorm"),
        },
        "text_model": {
            "token_embedding": get("text_model.embeddings.token_embedding.weight"),
            "position_embedding": get("text_model.embeddings.position_embedding.weight"),
            "encoder": encoder("text_model", spec.text.num_layers),
            "final_layer_norm": ln("text_model.final_layer_norm"),
        },
        "visual_projection": linear("visual_projection", bias=False),
        "text_projection": linear("text_projection", bias=False),
    }
    unknown = sorted(k for k in state if k not in used and not _IGNORED_KEYS.fullmatch(k))
    if unknown:
        shown = ", ".join(unknown[:8]) + (" ..." if len(unknown) > 8 else "")
        raise CLIPError(f"{source}: {len(unknown)} tensors do not belong to a CLIPModel of this config: {shown}")
    expected = jax.eval_shape(lambda: init_params(spec))
    got_flat = {jax.tree_util.keystr(k): v.shape for k, v in jax.tree_util.tree_leaves_with_path(params)}
    for k, v in jax.tree_util.tree_leaves_with_path(expected):
        name = jax.tree_util.keystr(k)
        if got_flat.get(name) != v.shape:
            raise CLIPError(
                f"{source}: param {name} has shape {got_flat.get(name)}, the config implies {v.shape}"
                " (does config.json match the weights?)"
            )
    return params


def load_checkpoint(path: str | os.PathLike) -> tuple[CLIPSpec, dict, ImagePreprocess]:
    """(spec, fp32 numpy params, preprocessing) of a local Hugging Face CLIP directory."""
    path = Path(path)
    spec = read_config(path)
    state = read_state_dict(path)
    params = convert_state_dict(state, spec, source=str(path))
    return spec, params, read_preprocess(path, spec.vision.image_size)


# --------------------------------------------------------------------------------------------
# Tokenisation


def load_tokenizer(path: str | os.PathLike):
    """transformers' CLIP tokenizer from local files (vocab.json + merges.txt, or tokenizer.json)."""
    path = Path(path)
    have_pair = all((path / f).is_file() for f in TOKENIZER_FILES)
    if not path.is_dir() or not (have_pair or (path / TOKENIZER_JSON).is_file()):
        raise CLIPError(
            f"CLIP tokenizer {str(path)!r}: needs {' + '.join(TOKENIZER_FILES)} or {TOKENIZER_JSON}"
            " in that directory (as published with openai/clip-vit-base-patch32); nothing is downloaded."
        )
    import transformers

    cls = getattr(transformers, "CLIPTokenizerFast", None) or transformers.CLIPTokenizer
    try:
        return cls.from_pretrained(str(path), local_files_only=True)
    except (OSError, ValueError) as e:
        raise CLIPError(f"CLIP tokenizer {str(path)!r}: cannot load: {e}") from e


def tokenize(tokenizer, texts: Sequence[str], max_length: int) -> np.ndarray:
    """int32 [len(texts), max_length] ids, right-padded (fixed shape for jit), truncated with
    the end-of-text token kept."""
    if isinstance(texts, str):
        raise CLIPError("tokenize expects a sequence of strings, got a single string")
    enc = tokenizer(list(texts), padding="max_length", truncation=True, max_length=max_length,
                    return_tensors="np")
    return np.asarray(enc["input_ids"], np.int32)


def _tokenizer_digest(path: Path) -> str:
    h = hashlib.sha256()
    for name in (*TOKENIZER_FILES, TOKENIZER_JSON, "tokenizer_config.json", "special_tokens_map.json"):
        f = path / name
        if f.is_file():
            h.update(name.encode() + b"\0" + hashlib.sha256(f.read_bytes()).digest())
    return h.hexdigest()[:16]


# --------------------------------------------------------------------------------------------
# Fingerprint


def weights_digest(params: Any) -> str:
    """sha256 over every leaf's path, dtype, shape and bytes, in sorted path order."""
    h = hashlib.sha256()
    leaves = sorted(jax.tree_util.tree_leaves_with_path(params), key=lambda kv: jax.tree_util.keystr(kv[0]))
    for k, v in leaves:
        a = np.ascontiguousarray(np.asarray(v))
        h.update(f"{jax.tree_util.keystr(k)}|{a.dtype.str}|{a.shape}\0".encode())
        h.update(a.reshape(-1).view(np.uint8).data)  # the bytes tobytes() would copy
    return h.hexdigest()


def encoder_fingerprint(name: str, params: Any, preprocess: ImagePreprocess, **settings: Any) -> str:
    """A short stable id of a frozen encoder: its name, a hash of its weights, its preprocessing
    and any further settings that change the embeddings (compute dtype, text length, ...).

    Same inputs give the same string across processes; any changed weight or setting changes it.
    """
    payload = {
        "name": name,
        "weights": weights_digest(params),
        "preprocess": preprocess.to_dict(),
        "settings": {k: settings[k] for k in sorted(settings)},
    }
    digest = hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:16]
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", name) or "encoder"
    return f"{safe}-{digest}"


# --------------------------------------------------------------------------------------------
# The loaded encoder


class CLIPEncoder:
    """A frozen CLIP: params on device, jitted image/text encoders, preprocessing, tokenizer.

    `encode_images(uint8 [B, H, W, 3])` and `encode_texts([str])` return float32 [B, P]
    (jax arrays, unnormalised unless `normalize=True`, as `CLIPModel.get_*_features`).
    Each distinct input shape compiles once; pad batches to a few fixed sizes.
    """

    def __init__(self, spec: CLIPSpec, params: Any, preprocess: ImagePreprocess | None = None,
                 *, name: str = DEFAULT_NAME, dtype: Any = jnp.float32,
                 tokenizer: Any = None, tokenizer_digest: str = "", max_text_length: int | None = None):
        preprocess = preprocess or ImagePreprocess.for_image_size(spec.vision.image_size)
        oh, ow = preprocess.output_size(spec.vision.image_size, spec.vision.image_size)
        if preprocess.do_center_crop and (oh, ow) != (spec.vision.image_size,) * 2:
            raise CLIPError(
                f"preprocessing crops to {oh}x{ow} but the vision tower takes"
                f" {spec.vision.image_size}x{spec.vision.image_size}"
            )
        self.spec, self.preprocess, self.name = spec, preprocess, name
        self.dtype = jnp.dtype(dtype)
        self.tokenizer, self._tokenizer_digest = tokenizer, tokenizer_digest
        self.max_text_length = int(max_text_length or spec.text.max_position_embeddings)
        self.params = jax.tree_util.tree_map(jnp.asarray, params)
        self.model = CLIPModel(spec, dtype=self.dtype)
        self._fingerprint: str | None = None
        self._image_fns: dict[bool, Callable] = {}
        self._text_fns: dict[bool, Callable] = {}

    # -- pure functions, for callers that jit/shard themselves ----------------------------
    def image_fn(self, normalize: bool = False) -> Callable[[Any, jax.Array], jax.Array]:
        """Jitted `(params, uint8 images [B,H,W,3]) -> [B, P]`, preprocessing included."""
        if normalize not in self._image_fns:
            model, pre, dt = self.model, self.preprocess, self.dtype

            def fn(params, images):
                pixels = preprocess_images(images, pre, dtype=dt)
                return model.apply({"params": params}, pixels, normalize, method=CLIPModel.encode_image)

            self._image_fns[normalize] = jax.jit(fn)
        return self._image_fns[normalize]

    def text_fn(self, normalize: bool = False) -> Callable[[Any, jax.Array], jax.Array]:
        """Jitted `(params, int32 ids [B, L]) -> [B, P]`."""
        if normalize not in self._text_fns:
            model = self.model

            def fn(params, ids):
                return model.apply({"params": params}, ids, normalize, method=CLIPModel.encode_text)

            self._text_fns[normalize] = jax.jit(fn)
        return self._text_fns[normalize]

    # -- conveniences ----------------------------------------------------------------------
    def encode_images(self, images: np.ndarray | jax.Array, normalize: bool = False) -> jax.Array:
        if images.ndim != 4 or images.shape[-1] != self.spec.vision.num_channels or images.dtype != np.uint8:
            raise CLIPError(
                f"expected uint8 images [B, H, W, {self.spec.vision.num_channels}],"
                f" got {images.dtype} {tuple(images.shape)}"
            )
        return self.image_fn(normalize)(self.params, images)

    def tokenize(self, texts: Sequence[str]) -> np.ndarray:
        if self.tokenizer is None:
            raise CLIPError(
                f"encoder {self.name!r} has no tokenizer: its checkpoint directory needs"
                f" {' + '.join(TOKENIZER_FILES)} or {TOKENIZER_JSON} to encode text"
            )
        return tokenize(self.tokenizer, texts, self.max_text_length)

    def encode_texts(self, texts: Sequence[str], normalize: bool = False) -> jax.Array:
        return self.text_fn(normalize)(self.params, jnp.asarray(self.tokenize(texts)))

    def fingerprint(self) -> str:
        """See `encoder_fingerprint`; includes compute dtype, text length and tokenizer files."""
        if self._fingerprint is None:
            self._fingerprint = encoder_fingerprint(
                self.name, self.params, self.preprocess, spec=self.spec.to_dict(), dtype=self.dtype.name,
                max_text_length=self.max_text_length, tokenizer=self._tokenizer_digest,
            )
        return self._fingerprint

    @property
    def embedding_dim(self) -> int:
        return self.spec.projection_dim

    @classmethod
    def random(cls, config: Any = None, seed: int = 0, *, towers: str = "both", **kw) -> "CLIPEncoder":
        """Random weights (timing, tests).  config: a CLIPConfig / CLIPSpec; default ViT-B/32."""
        spec = config if isinstance(config, CLIPSpec) else CLIPSpec.from_hf(config or vit_b32_config())
        kw.setdefault("name", f"random-clip-seed{seed}")
        return cls(spec, init_params(spec, seed, towers), **kw)


def load_encoder(path: str | os.PathLike, *, name: str | None = None, dtype: Any = jnp.float32,
                 require_tokenizer: bool = False) -> CLIPEncoder:
    """A `CLIPEncoder` from a local Hugging Face CLIP directory (never downloads).

    The tokenizer loads when its files are present (required if `require_tokenizer`);
    preprocessing comes from preprocessor_config.json when present, else CLIP's defaults.
    `name` defaults to the directory's name and enters the fingerprint.
    """
    path = Path(path)
    spec, params, preprocess = load_checkpoint(path)
    has_tok = all((path / f).is_file() for f in TOKENIZER_FILES) or (path / TOKENIZER_JSON).is_file()
    tokenizer = load_tokenizer(path) if (has_tok or require_tokenizer) else None
    return CLIPEncoder(
        spec, params, preprocess, name=name or path.resolve().name, dtype=dtype,
        tokenizer=tokenizer, tokenizer_digest=_tokenizer_digest(path) if tokenizer is not None else "",
    )
