"""A tiny random CLIP checkpoint directory, as `save_pretrained` writes it (tests only; no hub).

A random `transformers.CLIPModel` of a tiny `CLIPConfig`, a tiny BPE tokenizer (vocab.json +
merges.txt) and a preprocessor config, in the layout of `openai/clip-vit-base-patch32`.
"""

from __future__ import annotations

import json
from pathlib import Path

import transformers

LETTERS = "abcdefghijklmnopqrstuvwxyz"
MERGES = ["t h", "th e</w>", "c u", "cu b", "cub e</w>", "u p</w>", "p i", "pi c", "pic k</w>"]
TEXT_LEN = 16
IMAGE = 32


def _vocab() -> dict[str, int]:
    tokens = ["<|startoftext|>", "<|endoftext|>"] + list(LETTERS) + [c + "</w>" for c in LETTERS]
    tokens += ["".join(m.split()) for m in MERGES]
    return {t: i for i, t in enumerate(tokens)}


def _write_tokenizer(d: Path) -> None:
    (d / "vocab.json").write_text(json.dumps(_vocab()))
    (d / "merges.txt").write_text("#version: 0.2\n" + "\n".join(MERGES) + "\n")


def _tiny_config(eos_token_id: int = 1):
    vocab = len(_vocab())
    text = dict(vocab_size=vocab, hidden_size=24, intermediate_size=40, num_hidden_layers=2,
                num_attention_heads=4, max_position_embeddings=TEXT_LEN, hidden_act="quick_gelu",
                bos_token_id=0, eos_token_id=eos_token_id, pad_token_id=1)
    vision = dict(hidden_size=32, intermediate_size=48, num_hidden_layers=2, num_attention_heads=4,
                  image_size=IMAGE, patch_size=8, hidden_act="quick_gelu")
    return transformers.CLIPConfig(text_config=text, vision_config=vision, projection_dim=16)


def _processor_class():
    # CLIPImageProcessor's PIL backend: the processor transformers 5 uses without torchvision
    # (and the only one in 4.x).  Its torchvision backend resizes differently (see report).
    return getattr(transformers, "CLIPImageProcessorPil", None) or transformers.CLIPImageProcessor


def write_tiny_clip(d: Path, seed: int = 0):
    """Writes the checkpoint into `d`; returns the torch model it came from."""
    import torch

    torch.manual_seed(seed)
    model = transformers.CLIPModel(_tiny_config()).eval()
    with torch.no_grad():  # non-trivial LayerNorm params so the converter's mapping is tested
        for name, p in model.named_parameters():
            if "layer_norm" in name or "layrnorm" in name:
                p.add_(0.1 * torch.randn_like(p))
    model.save_pretrained(d)
    _write_tokenizer(d)
    _processor_class()(size={"shortest_edge": IMAGE}, crop_size={"height": IMAGE, "width": IMAGE}).save_pretrained(d)
    assert (Path(d) / "model.safetensors").is_file()
    return model
