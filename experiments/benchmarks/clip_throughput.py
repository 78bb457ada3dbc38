"""CLIP ViT-B/32 image-encoding throughput (images/s) of `sarm_jax.models.clip`, random weights.

Commands (one GPU; the project installed with its GPU extra, `pip install -e '.[cuda]'`):

    PYTHONPATH=. python experiments/benchmarks/clip_throughput.py
    PYTHONPATH=. python experiments/benchmarks/clip_throughput.py --budget-s=230 \
        --batch-sizes=256,1024,2048 --fp32-batch-sizes=1024 --large-batch-sizes=1024 --cache-episodes=32
    PYTHONPATH=. python experiments/benchmarks/clip_throughput.py --batch-sizes=512,1024 \
        --dtypes=bfloat16 --large=480x640

Rows (one per dtype x input x batch):
- `pixels`: the towers alone on already-normalised 224x224 pixels (model cost);
- `uint8 224x224`: uint8 frames -> preprocessing (no resize needed) -> embedding;
- `uint8 HxW` (--large): uint8 frames -> Pillow-exact bicubic resize + crop -> embedding.
Inputs are generated on the device, so host-to-device copies are not timed.  Timing: one
compile + `--warmup` calls, then `--iters` calls, blocking on the result of the last one
(calls queue on one stream, so this is throughput).  Target: at least 25,600 images/s on one
H100/H200, the PyTorch bf16 figure at batch 1024 (RESULTS.md section 6).
`--budget-s` stops the sweep early (rows not run are listed), so a run fits a time limit.
`--cache-episodes=N` also times `sarm_jax.data.embeddings.build_cache` on N in-memory episodes.

Measured figures, with their machine, command and commit, are in
experiments/benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from sarm_jax.models import clip as C

TARGET = 25_600


def _parse_size(s: str) -> tuple[int, int]:
    h, w = s.lower().split("x")
    return int(h), int(w)


def _time(fn, args, iters: int, warmup: int) -> tuple[float, float]:
    """(compile+first call seconds, seconds per call)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    t0 = time.perf_counter()
    out = None
    for _ in range(iters):
        out = fn(*args)
    jax.block_until_ready(out)
    return first, (time.perf_counter() - t0) / iters


class _MemoryDataset:
    """EpisodeDataset's reading API over episodes already in memory (decode is not timed)."""

    def __init__(self, path, episodes):
        self.path, self.episodes = path, episodes

    def __len__(self):
        return len(self.episodes)

    def metadata(self, i):
        return {"index": i, **self.episodes[i].metadata()}

    def episode(self, i):
        return self.episodes[i]


def _bench_cache(spec, params, args, s: int) -> None:
    """Embedding-cache build rate: pack frames into batches, encode, hash, write float16 memmaps."""
    import tempfile

    from sarm_jax.data.embeddings import build_cache
    from sarm_jax.data.episode import Episode

    rng = np.random.default_rng(0)
    t = args.cache_frames
    base = rng.integers(0, 256, (t, s, s, 3), dtype=np.uint8)
    eps = [Episode(episode_id=f"ep{i:04d}", task="lift the cube", fps=30.0, images={"top": np.roll(base, i, axis=0)},
                   joint_state=np.zeros((t, 8), np.float32), action=np.zeros((t, 7), np.float32))
           for i in range(args.cache_episodes)]
    enc = C.CLIPEncoder(spec, params, dtype=jnp.dtype(args.cache_dtype), name="bench")
    enc.encode_texts = lambda texts, normalize=False: jnp.zeros((len(texts), spec.projection_dim))  # image tower only
    jax.block_until_ready(enc.encode_images(base[: args.cache_batch]))  # compile outside the timing
    with tempfile.TemporaryDirectory() as tmp:
        ds = _MemoryDataset(f"{tmp}/bench_ds", eps)
        t0 = time.perf_counter()
        cache = build_cache(ds, enc, batch_size=args.cache_batch, progress=False)
        secs = time.perf_counter() - t0
        n = cache.build_stats["encoded_frames"]
        print(f"cache build ({args.cache_dtype}, batch {args.cache_batch}): {n:,} frames"
              f" of {s}x{s} in {secs:.2f} s = {n / secs:,.0f} frames/s (in-memory episodes, decode not timed;"
              f" batch packing, host-to-device copies and float16 memmap writes included)", flush=True)


def _parse_args(argv) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch-sizes", default="256,1024,2048")
    ap.add_argument("--dtypes", default="bfloat16,float32")
    ap.add_argument("--large", default="480x640", help="HxW of the resized-input rows; '' to skip")
    ap.add_argument("--large-batch-sizes", default="1024")
    ap.add_argument("--fp32-batch-sizes", default="1024", help="batch sizes for float32 rows")
    ap.add_argument("--inputs", default="pixels,uint8,large")
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--budget-s", type=float, default=400.0)
    ap.add_argument("--tiny", action="store_true", help="a tiny CLIP (CPU smoke test of this script)")
    ap.add_argument("--cache-episodes", type=int, default=0,
                    help="also time build_cache on this many in-memory episodes (0: skip)")
    ap.add_argument("--cache-frames", type=int, default=1000, help="frames per cache-benchmark episode")
    ap.add_argument("--cache-batch", type=int, default=1024)
    ap.add_argument("--cache-dtype", default="bfloat16")
    return ap.parse_args(argv)


def _image_tower(tiny: bool):
    """(spec, params on the device) of a random CLIP ViT-B/32, or of a tiny CLIP."""
    if tiny:
        import transformers

        cfg = transformers.CLIPConfig(
            text_config=dict(hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2),
            vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                               image_size=32, patch_size=8),
            projection_dim=16,
        )
    else:
        cfg = C.vit_b32_config()
    spec = C.CLIPSpec.from_hf(cfg)
    return spec, jax.device_put(C.init_params(spec, seed=0, towers="image"))


def _encode_fn(enc, inp: str, b: int, s: int, large: tuple[int, int] | None, key):
    """(the jitted encoder of one row, its input): the towers on pixels, or uint8 frames to embeddings."""
    if inp == "pixels":
        x = jax.random.normal(key, (b, s, s, 3), jnp.float32).astype(enc.dtype)
        model = enc.model
        return jax.jit(lambda p, x: model.apply({"params": p}, x, method=C.CLIPModel.encode_image)), x
    h, w = (s, s) if inp == "uint8" else large
    return enc.image_fn(), jax.random.bits(key, (b, h, w, 3), jnp.uint8)


def _bench_rows(args, spec, params, start: float):
    """Times every dtype x input x batch row within the budget: (rows (dtype, input, batch,
    images/s), rows skipped, uint8 embeddings of 64 images per dtype)."""
    s = spec.vision.image_size
    batches = [int(b) for b in args.batch_sizes.split(",") if b]
    fp32_batches = [int(b) for b in args.fp32_batch_sizes.split(",") if b]
    large_batches = [int(b) for b in args.large_batch_sizes.split(",") if b]
    inputs = [i for i in args.inputs.split(",") if i]
    large = _parse_size(args.large) if args.large else None
    rows: list[tuple[str, str, int, float]] = []
    skipped: list[str] = []
    embeds: dict[str, np.ndarray] = {}
    key = jax.random.PRNGKey(0)
    for dtype_name in [d for d in args.dtypes.split(",") if d]:
        dtype = jnp.dtype(dtype_name)
        enc = C.CLIPEncoder(spec, params, dtype=dtype, name="bench")
        plan = []
        for inp in inputs:
            if inp == "large" and large is None:
                continue
            bs = large_batches if inp == "large" else (batches if dtype != jnp.float32 else fp32_batches)
            plan += [(inp, b) for b in bs]
        for inp, b in plan:
            label = f"{dtype_name:8s} " + {"pixels": "pixels", "uint8": f"uint8 {s}x{s}",
                                           "large": f"uint8 {large[0]}x{large[1]}" if large else ""}[inp]
            if time.perf_counter() - start > args.budget_s:
                skipped.append(f"{label} batch {b}")
                continue
            try:
                fn, x = _encode_fn(enc, inp, b, s, large, key)
                first, per = _time(fn, (enc.params, x), args.iters, args.warmup)
            except Exception as e:  # report and go on: e.g. out of memory at a large batch
                msg = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
                print(f"{label} batch {b:5d}: FAILED {type(e).__name__}: {msg}", flush=True)
                continue
            rate = b / per
            rows.append((dtype_name, inp, b, rate))
            print(f"{label:30s} batch {b:5d}: {rate:10,.0f} images/s  ({per * 1e3:7.2f} ms/batch,"
                  f" compile+first {first:5.1f} s)", flush=True)
            if inp == "uint8" and f"{dtype_name}" not in embeds:
                embeds[dtype_name] = np.asarray(fn(enc.params, x[:64]))
    return rows, skipped, embeds


def main(argv=None) -> int:
    args = _parse_args(argv)
    start = time.perf_counter()
    dev = jax.devices()[0]
    print(f"device: {dev.platform} {dev.device_kind} x{jax.device_count()} | jax {jax.__version__}"
          f" | default matmul precision {jax.config.jax_default_matmul_precision}", flush=True)
    spec, params = _image_tower(args.tiny)
    s = spec.vision.image_size
    print(f"model: {'tiny CLIP' if args.tiny else 'CLIP ViT-B/32'} image tower, {s}x{s}, random weights", flush=True)
    rows, skipped, embeds = _bench_rows(args, spec, params, start)

    if args.cache_episodes:
        _bench_cache(spec, params, args, s)

    if "bfloat16" in embeds and "float32" in embeds:
        a, f = embeds["bfloat16"], embeds["float32"]
        cos = (a * f).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(f, axis=1)
        print(f"bf16 vs fp32 embeddings ({len(a)} random uint8 images, random weights): cosine min {cos.min():.5f}"
              f" mean {cos.mean():.5f}")
    if skipped:
        print(f"not run (over --budget-s {args.budget_s:.0f}): " + "; ".join(skipped))
    full = [r for r in rows if r[1] == "uint8"]
    if full:
        best = max(full, key=lambda r: r[3])
        verdict = "meets" if best[3] >= TARGET else "BELOW"
        print(f"best uint8 {s}x{s} -> embedding: {best[3]:,.0f} images/s ({best[0]}, batch {best[2]})"
              f" on {dev.device_kind}: {verdict} the {TARGET:,} images/s target")
    print(f"total {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
