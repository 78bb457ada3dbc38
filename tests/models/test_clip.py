"""Flax CLIP against transformers' PyTorch CLIPModel, CLIPImageProcessor and CLIP tokenizer.

Every model here is a tiny random CLIPConfig built by the test and saved with save_pretrained;
the tokenizer is a tiny BPE vocabulary written by the test.  Nothing touches the network.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sarm_jax.models import clip as C

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

from tiny_clip import IMAGE, MERGES, TEXT_LEN, _processor_class, _tiny_config, _vocab, _write_tokenizer, write_tiny_clip  # noqa: E402,F401

pytestmark = pytest.mark.compile_bound


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    """A tiny random CLIP checkpoint directory + the torch model it came from."""
    d = tmp_path_factory.mktemp("tiny_clip")
    return d, write_tiny_clip(d)


@pytest.fixture(scope="module")
def encoder(ckpt):
    return C.load_encoder(ckpt[0])


def _torch_image(model, pixels_nhwc: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        out = model.get_image_features(pixel_values=torch.from_numpy(pixels_nhwc.transpose(0, 3, 1, 2).copy()))
    return (out.pooler_output if hasattr(out, "pooler_output") else out).numpy()


def _torch_text(model, ids: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    kw = {"attention_mask": torch.from_numpy(mask)} if mask is not None else {}
    with torch.no_grad():
        out = model.get_text_features(input_ids=torch.from_numpy(ids.astype(np.int64)), **kw)
    return (out.pooler_output if hasattr(out, "pooler_output") else out).numpy()


# ---------------------------------------------------------------------------------------------
# Parity


def test_image_and_text_embeddings_match_torch(ckpt, encoder):
    _, model = ckpt
    rng = np.random.default_rng(0)
    pixels = rng.normal(size=(3, IMAGE, IMAGE, 3)).astype(np.float32)
    ours = encoder.model.apply({"params": encoder.params}, pixels, method=C.CLIPModel.encode_image)
    ref = _torch_image(model, pixels)
    assert ours.shape == (3, 16) and ours.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(ours), ref, atol=1e-4, rtol=0)
    assert np.abs(ref).max() > 0.1  # the comparison is not between two near-zero vectors

    texts = ["pick the cube up", "the cube", "pick up the red cube and the blue cube please now"]
    tok = encoder.tokenizer
    enc = tok(texts, padding="max_length", truncation=True, max_length=TEXT_LEN, return_tensors="np")
    ref_t = _torch_text(model, enc["input_ids"], enc["attention_mask"])  # torch uses the padding mask
    ours_t = np.asarray(encoder.encode_texts(texts))
    np.testing.assert_allclose(ours_t, ref_t, atol=1e-4, rtol=0)
    normed = np.asarray(encoder.encode_texts(texts, normalize=True))
    np.testing.assert_allclose(normed, ref_t / np.linalg.norm(ref_t, axis=1, keepdims=True), atol=1e-5)


def test_uint8_images_end_to_end_match_processor_and_torch(ckpt, encoder):
    d, model = ckpt
    rng = np.random.default_rng(1)
    images = rng.integers(0, 256, size=(2, 40, 52, 3), dtype=np.uint8)
    proc = _processor_class().from_pretrained(d)
    pixels = proc(images=list(images), return_tensors="np")["pixel_values"].transpose(0, 2, 3, 1)
    ref = _torch_image(model, pixels)
    np.testing.assert_allclose(np.asarray(encoder.encode_images(images)), ref, atol=1e-4, rtol=0)
    normed = np.asarray(encoder.encode_images(images, normalize=True))
    np.testing.assert_allclose(np.linalg.norm(normed, axis=1), 1.0, atol=1e-6)


def test_legacy_eos_id_two_pools_at_argmax(tmp_path):
    # openai/clip-vit-base-patch32's config says eos_token_id=2; transformers then pools at the
    # largest id.  Ids are given directly, with the largest id not at the eos=2 position.
    torch.manual_seed(1)
    model = transformers.CLIPModel(_tiny_config(eos_token_id=2)).eval()
    model.save_pretrained(tmp_path)
    enc = C.load_encoder(tmp_path)
    assert enc.tokenizer is None and enc.spec.text.eos_token_id == 2
    vocab = enc.spec.text.vocab_size
    ids = np.array([[0, 5, 9, vocab - 1, 2, 2, 2, 2], [0, 2, 7, 3, 4, vocab - 2, 1, 1]], np.int32)
    ours = np.asarray(enc.text_fn()(enc.params, jnp.asarray(ids)))
    np.testing.assert_allclose(ours, _torch_text(model, ids), atol=1e-4, rtol=0)


def test_pytorch_bin_checkpoint_loads_same_params(ckpt, tmp_path):
    d, model = ckpt
    for f in ("config.json", "vocab.json", "merges.txt"):
        shutil.copy(d / f, tmp_path / f)
    torch.save(model.state_dict(), tmp_path / "pytorch_model.bin")
    _, from_bin, _ = C.load_checkpoint(tmp_path)
    _, from_st, _ = C.load_checkpoint(d)
    assert C.weights_digest(from_bin) == C.weights_digest(from_st)


def test_vit_b32_config_matches_published_architecture():
    spec = C.CLIPSpec.from_hf(C.vit_b32_config())
    v, t = spec.vision, spec.text
    assert (v.hidden_size, v.num_layers, v.num_heads, v.intermediate_size) == (768, 12, 12, 3072)
    assert (v.image_size, v.patch_size, spec.num_patches) == (224, 32, 49)
    assert (t.hidden_size, t.num_layers, t.num_heads, t.vocab_size, t.max_position_embeddings) == (512, 12, 8, 49408, 77)
    assert spec.projection_dim == 512 and v.hidden_act == t.hidden_act == "quick_gelu" and t.eos_token_id == 2
    shapes = jax.eval_shape(lambda: C.init_params(spec))
    n = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(shapes))
    assert n == 151_277_312  # transformers' CLIPModel count (151,277,313) minus logit_scale
    # spec round-trips through config.json contents
    assert C.CLIPSpec.from_hf(json.loads(C.vit_b32_config().to_json_string())) == spec


# ---------------------------------------------------------------------------------------------
# jit / batch invariance / dtype


def test_batch_invariance_and_bf16(ckpt, encoder):
    d, _ = ckpt
    rng = np.random.default_rng(2)
    images = rng.integers(0, 256, size=(4, IMAGE, IMAGE, 3), dtype=np.uint8)
    full = np.asarray(encoder.encode_images(images))
    single = np.concatenate([np.asarray(encoder.encode_images(images[i:i + 1])) for i in range(4)])
    np.testing.assert_allclose(full, single, atol=1e-5, rtol=0)
    again = np.asarray(encoder.encode_images(images))
    np.testing.assert_array_equal(full, again)  # deterministic

    bf16 = C.load_encoder(d, dtype=jnp.bfloat16)
    low = np.asarray(bf16.encode_images(images))
    assert low.dtype == np.float32
    cos = (low * full).sum(1) / np.linalg.norm(low, axis=1) / np.linalg.norm(full, axis=1)
    assert cos.min() > 0.995, cos
    assert not np.array_equal(low, full)  # bf16 compute really happened
    assert bf16.fingerprint() != encoder.fingerprint()


# ---------------------------------------------------------------------------------------------
# Preprocessing vs CLIPImageProcessor


def _smooth(h, w, seed):
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    ph = np.random.default_rng(seed).uniform(0, 6, size=3)
    chans = [127.5 + 120 * np.sin(xx / (9 + 3 * c) + ph[c]) * np.cos(yy / (13 + 2 * c)) for c in range(3)]
    return np.clip(np.stack(chans, -1), 0, 255).round().astype(np.uint8)


@pytest.mark.parametrize("kwargs", [
    {},  # CLIP defaults: shortest edge 224, bicubic, crop 224
    {"resample": 2, "size": {"shortest_edge": 20}, "crop_size": {"height": 16, "width": 18}},
    {"size": {"height": 30, "width": 20}, "crop_size": {"height": 24, "width": 24}},  # crop pads
])
def test_preprocessing_equals_clip_image_processor(kwargs):
    proc = _processor_class()(**kwargs)
    cfg = C.ImagePreprocess.from_dict(proc.to_dict())
    sizes = [(224, 224), (300, 400), (401, 299), (100, 150), (225, 224), (37, 53)] if not kwargs else [(45, 61), (64, 40)]
    rng = np.random.default_rng(3)
    fn = jax.jit(lambda x: C.preprocess_images(x, cfg))
    worst = 0.0
    for i, (h, w) in enumerate(sizes):
        images = np.stack([rng.integers(0, 256, (h, w, 3), dtype=np.uint8), _smooth(h, w, i)])
        ref = proc(images=list(images), return_tensors="np")["pixel_values"].transpose(0, 2, 3, 1)
        ours = np.asarray(fn(images))
        assert ours.shape == ref.shape and ours.dtype == np.float32
        worst = max(worst, float(np.abs(ours - ref).max()))
    # Measured: identical (max |diff| = 0) -- the resize is Pillow's integer arithmetic and the
    # value mapping the processor's own float ops; 1e-6 only allows for float32 rounding order.
    assert worst <= 1e-6, worst


def test_preprocess_config_from_checkpoint_and_defaults(ckpt, tmp_path):
    d, _ = ckpt
    cfg = C.read_preprocess(d)
    assert (cfg.shortest_edge, cfg.crop_height, cfg.crop_width, cfg.resample) == (IMAGE, IMAGE, IMAGE, 3)
    assert C.read_preprocess(tmp_path) == C.ImagePreprocess()  # no file: CLIP defaults
    legacy = C.ImagePreprocess.from_dict({"size": 224, "crop_size": 224, "do_center_crop": True, "resample": 3,
                                          "image_mean": list(C.OPENAI_CLIP_MEAN), "image_std": list(C.OPENAI_CLIP_STD)})
    assert legacy == C.ImagePreprocess()
    assert C.ImagePreprocess().output_size(480, 640) == (224, 224)
    assert C.ImagePreprocess().resized_size(480, 640) == (224, 298)
    with pytest.raises(C.CLIPError, match="unsupported resample 0"):
        C.ImagePreprocess.from_dict({"resample": 0})
    with pytest.raises(C.CLIPError, match="longest_edge"):
        C.ImagePreprocess.from_dict({"size": {"shortest_edge": 224, "longest_edge": 300}})


def test_preprocess_rejects_bad_images():
    with pytest.raises(C.CLIPError, match="expected uint8 images, got dtype float32"):
        C.preprocess_images(np.zeros((1, 8, 8, 3), np.float32))
    with pytest.raises(C.CLIPError, match=r"expected images uint8 \[B, H, W, C\], got shape \(8, 8, 3\)"):
        C.preprocess_images(np.zeros((8, 8, 3), np.uint8))


# ---------------------------------------------------------------------------------------------
# Tokenizer


def test_tokenizer_fixed_length_and_truncation(ckpt, encoder):
    v = _vocab()
    ids = encoder.tokenize(["pick the cube up", "the " * 40])
    assert ids.shape == (2, TEXT_LEN) and ids.dtype == np.int32
    bos, eos = v["<|startoftext|>"], v["<|endoftext|>"]
    assert list(ids[0, :6]) == [bos, v["pick</w>"], v["the</w>"], v["cube</w>"], v["up</w>"], eos]
    assert (ids[0, 6:] == eos).all()  # CLIP pads with <|endoftext|>
    assert ids[1, 0] == bos and ids[1, -1] == eos and (ids[1, 1:-1] == v["the</w>"]).all()  # eos kept
    with pytest.raises(C.CLIPError, match="single string"):
        encoder.tokenize("the cube")


def test_missing_tokenizer_files_are_named(ckpt, tmp_path):
    d, _ = ckpt
    for f in ("config.json", "model.safetensors"):
        shutil.copy(d / f, tmp_path / f)
    enc = C.load_encoder(tmp_path)
    assert enc.tokenizer is None
    with pytest.raises(C.CLIPError, match=r"has no tokenizer: .*needs vocab\.json \+ merges\.txt or tokenizer\.json"):
        enc.encode_texts(["the cube"])
    (tmp_path / "vocab.json").write_text(json.dumps(_vocab()))  # merges.txt still missing
    with pytest.raises(C.CLIPError, match=r"needs vocab\.json \+ merges\.txt or tokenizer\.json.*nothing is downloaded"):
        C.load_encoder(tmp_path, require_tokenizer=True)


# ---------------------------------------------------------------------------------------------
# Checkpoint errors


def test_missing_checkpoint_files_fail_clearly(ckpt, tmp_path):
    d, _ = ckpt
    with pytest.raises(C.CLIPError) as e:
        C.load_encoder(tmp_path / "no_such_dir")
    msg = str(e.value)
    assert isinstance(e.value, ValueError)
    for part in ("no_such_dir", "directory does not exist", "config.json", "model.safetensors", "Nothing is downloaded"):
        assert part in msg, msg
    shutil.copy(d / "config.json", tmp_path / "config.json")
    with pytest.raises(C.CLIPError, match="model.safetensors is missing.*Nothing is downloaded"):
        C.load_encoder(tmp_path)
    (tmp_path / "config.json").unlink()
    shutil.copy(d / "model.safetensors", tmp_path / "model.safetensors")
    with pytest.raises(C.CLIPError, match="config.json is missing"):
        C.load_encoder(tmp_path)


def test_config_weight_mismatch_is_named(ckpt, tmp_path):
    d, _ = ckpt
    shutil.copy(d / "model.safetensors", tmp_path / "model.safetensors")
    cfg = json.loads((d / "config.json").read_text())
    cfg["vision_config"]["num_hidden_layers"] = 3
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(C.CLIPError, match=r"tensor 'vision_model\.encoder\.layers\.2\.self_attn\.q_proj\.weight' is missing"):
        C.load_encoder(tmp_path)
    cfg["vision_config"]["num_hidden_layers"] = 1
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(C.CLIPError, match=r"tensors do not belong to a CLIPModel.*vision_model\.encoder\.layers\.1\."):
        C.load_encoder(tmp_path)
    cfg["vision_config"]["num_hidden_layers"] = 2
    cfg["text_config"]["intermediate_size"] = 41
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(C.CLIPError, match=r"param \['text_model'\]\['encoder'\]\['layers_0'\]\['fc1'\]\['bias'\] has shape \(40,\), the config implies \(41,\)"):
        C.load_encoder(tmp_path)
    cfg["model_type"] = "clip_vision_model"
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(C.CLIPError, match="expected a full CLIP config"):
        C.load_encoder(tmp_path)


# ---------------------------------------------------------------------------------------------
# Fingerprint


def test_fingerprint_is_stable_and_sensitive(ckpt, encoder):
    d, _ = ckpt
    fp = encoder.fingerprint()
    assert fp.startswith(d.name + "-") and len(fp) == len(d.name) + 17
    assert C.load_encoder(d).fingerprint() == fp  # fresh load, same id
    spec, params, pre = C.load_checkpoint(d)
    base = C.encoder_fingerprint("clip", params, pre)
    assert base == C.encoder_fingerprint("clip", jax.tree_util.tree_map(np.copy, params), pre)
    bumped = jax.tree_util.tree_map(np.copy, params)
    bumped["text_projection"]["kernel"][0, 0] += 1e-3
    assert C.encoder_fingerprint("clip", bumped, pre) != base
    other_pre = dataclasses.replace(pre, resample=2)
    assert C.encoder_fingerprint("clip", params, other_pre) != base
    assert C.encoder_fingerprint("clip", params, pre, dtype="bfloat16") != base
    assert C.encoder_fingerprint("clip2", params, pre) != base
