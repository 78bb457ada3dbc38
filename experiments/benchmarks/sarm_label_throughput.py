r"""SARM progress-labelling throughput (frames/s), through the project's real labelling path.

Command (one GPU, about 2-3 minutes; the project installed with its GPU extra,
`pip install -e '.[cuda]'`):

  PYTHONPATH=. python experiments/benchmarks/sarm_label_throughput.py \
      --source=dataset --clip=vit-b32 --episodes=40 --frames=500 --budget-s=420
  PYTHONPATH=. python experiments/benchmarks/sarm_label_throughput.py --source=arrays

Targets (RESULTS.md section 1), paper-size model: >= 20,000 frames/s labelled from cached embeddings and
>= 10,000 frames/s including CLIP ViT-B/32 encoding of each frame once.  The verdict lines
compare *dataset* frames/s with both heads labelled (the strict reading).  Per-head figures
(one head's pass, the unit of `--source=arrays`) are printed beside them.  Measured figures,
with their machine, command and commit, are in experiments/benchmarks/RESULTS.md.

Modes
- `--source=arrays`: the jitted stage + subtask forward alone (`learner.predict`, one head) on
  random cached-embedding arrays already on the device, at each `--batch`; no host work.
- `--source=dataset` (the real path): writes, untimed, an RLDS dataset (`DatasetWriter`) of
  `--episodes` x `--frames` frames with a `top` camera of `--image_size`^2 uint8 frames (noise,
  as incompressible as camera data: 40 x 500 at 224 is 3 GB on disk), 14-d joint state and
  sparse/dense annotations; a random-weights CLIP saved as a local
  Hugging Face directory (`transformers.CLIPModel(config).save_pretrained` + a small offline
  BPE tokenizer; `--clip=vit-b32` is the real ViT-B/32 architecture, `--clip=tiny` a tiny one
  for CPU tests); and an untrained SARM `RewardModel` from `configs/tshirt_sarm.py` (the
  paper recipe: clip encoder, top camera + joint state, 9 frames at gap 30, sparse 5 + dense 8
  stages; `--layers/--d_model/--heads/--head_dim` shrink it).  It then times
  `sarm_jax.label_progress.label_dataset`, wall clock around the whole call:
    (a) "encode": no embedding cache present: dataset open, CLIP checkpoint load, decode of
        every frame, CLIP encoding of each frame once, cache write, then labelling of every
        frame under both heads, and writing the labels;
    (b) "cached": the same call again with the cache present (checked: the cache index is
        untouched, nothing is re-encoded): labelling from cached embeddings alone.
  Every call of label_dataset builds a fresh `jax.jit` and reloads the CLIP checkpoint, so
  each has a fixed cost independent of the dataset size (tracing/compiling, loading and
  fingerprinting the CLIP weights).  At benchmark sizes that cost rivals the work itself, so
  two figures are printed per case: `end-to-end` = frames / wall seconds of the call on the
  benchmark dataset, and `steady` = the marginal rate from two dataset sizes,
  (N_main - N_warm) / (T_main - T_warm), where the warm-up dataset is `--warmup-episodes`
  episodes of the same length labelled the same way just before (a first, untimed-for-the-
  rate call on it compiles everything; XLA executables go to a persistent compilation cache in
  the work directory so later calls trace and load instead of recompiling).  The steady rate
  is what a real dataset (hundreds of thousands of frames) sees.  Also printed: the labelling
  loop's own `seconds` from the label json written by label_dataset (both heads; it includes
  the predict function's trace/compile) and the cache build's `build_stats` (decode + encode +
  write, including the CLIP image function's trace/compile).
  Each cached call runs `--cached-repeats` times and each encode call (warm-up and main)
  `--encode-repeats` times from no cache; the fastest counts, and the steady rate
  from the median wall clocks is printed beside it (single runs vary widely).
  `--decode-threads` first times decoding alone with each thread count (`--decode-processes`:
  worker-process count); `--clip-probe` times the CLIP image function alone; `--cprofile`
  writes the main thread's profile of the (first) encode call.
Everything is written under `<workdir>/sarm_label_bench/` (default: a temporary directory) and
removed at the end unless `--keep`.  `--budget-s` skips the phases that would start after that
many seconds (they are listed), so a run fits a time limit.
`main(argv)` returns the figures as a dict (tests/reward/test_label_benchmark.py).
"""

from __future__ import annotations

import argparse
import cProfile
import contextlib
import io
import json
import os
import pstats
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# JAX is imported inside the functions that use it: decode worker processes re-import this
# script, and a JAX import would cost each of them about a second (decode_pool._worker_context).

REPO = Path(__file__).resolve().parents[2]
TARGET_CACHED = 20_000
TARGET_ENCODED = 10_000
_POOL = 32
TASK = "fold the shirt"  # letters and spaces only: the offline tokenizer knows every character

# ---------------------------------------------------------------------------------------------
# Offline CLIP checkpoint directory (random weights)

_LETTERS = "abcdefghijklmnopqrstuvwxyz"
_MERGES = ("t h", "th e</w>", "f o", "fo l", "fol d</w>", "s h", "sh i", "shi r", "shir t</w>")
# Special tokens last, as in openai's vocabulary (49406, 49407): end-of-text is the largest id,
# which transformers' legacy pooling rule (eos_token_id == 2, ViT-B/32's config) relies on.
_SPECIALS = ("<|startoftext|>", "<|endoftext|>")


def _vocab() -> dict[str, int]:
    tokens = list(_LETTERS) + [c + "</w>" for c in _LETTERS] + ["".join(m.split()) for m in _MERGES]
    return {t: i for i, t in enumerate(tokens + list(_SPECIALS))}


def clip_config(kind: str):
    """transformers.CLIPConfig: 'vit-b32' (openai/clip-vit-base-patch32's numbers) or 'tiny'."""
    import transformers

    from sarm_jax.models import clip

    if kind == "vit-b32":
        return clip.vit_b32_config()
    if kind != "tiny":
        raise ValueError(f"--clip must be 'vit-b32' or 'tiny', got {kind!r}")
    v = _vocab()
    text = dict(vocab_size=len(v), hidden_size=24, intermediate_size=48, num_hidden_layers=1, num_attention_heads=2,
                max_position_embeddings=16, hidden_act="quick_gelu", bos_token_id=v["<|startoftext|>"],
                eos_token_id=v["<|endoftext|>"], pad_token_id=v["<|endoftext|>"])
    vision = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2, image_size=32,
                  patch_size=8, hidden_act="quick_gelu")
    return transformers.CLIPConfig(text_config=text, vision_config=vision, projection_dim=16)


def write_clip_dir(directory: Path, kind: str, seed: int = 0) -> Path:
    """A local Hugging Face CLIP directory with random weights, a BPE tokenizer and a
    preprocessor config, in the layout `sarm_jax.models.clip.load_encoder` reads."""
    import torch
    import transformers

    from sarm_jax.models import clip

    directory.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    cfg = clip_config(kind)
    transformers.CLIPModel(cfg).eval().save_pretrained(directory)
    (directory / "vocab.json").write_text(json.dumps(_vocab()))
    (directory / "merges.txt").write_text("#version: 0.2\n" + "\n".join(_MERGES) + "\n")
    s = int(cfg.vision_config.image_size)
    (directory / "preprocessor_config.json").write_text(json.dumps({  # CLIPImageProcessor's fields
        "do_resize": True, "size": {"shortest_edge": s}, "resample": 3, "do_center_crop": True,
        "crop_size": {"height": s, "width": s}, "do_rescale": True, "rescale_factor": 1 / 255,
        "do_normalize": True, "image_mean": list(clip.OPENAI_CLIP_MEAN), "image_std": list(clip.OPENAI_CLIP_STD),
    }))
    return directory


# ---------------------------------------------------------------------------------------------
# Synthetic RLDS dataset


def _annotations(t: int, names) -> list[tuple[str, int, int]]:
    """`names` tiling [0, t-1] in equal parts."""
    edges = np.linspace(0, t, len(names) + 1).astype(int)
    return [(n, int(a), int(b) - 1) for n, a, b in zip(names, edges[:-1], edges[1:])]


def write_bench_dataset(directory: Path, *, episodes: int, frames: int, image_size: int, state_dim: int = 14,
                        seed: int = 0, prefix: str = "ep") -> Path:
    """`episodes` x `frames` frames, top camera only, alternating sparse/dense annotations."""
    from sarm_jax.data.episode import Episode
    from sarm_jax.data.rlds import DatasetWriter

    tshirt = _tshirt_module()
    protocols = {"sparse": tshirt.SPARSE_SUBTASKS, "dense": tshirt.DENSE_SUBTASKS}
    rng = np.random.default_rng(seed)
    # Distinct noise frames repeating only every _POOL frames, further apart than zstd's match
    # window (2 MiB at array_record's level 3): records are as incompressible as camera data
    # (raw + zstd ~1.04x), where smoothly moving content would shrink ~40x and decode faster.
    pool = rng.integers(0, 256, (_POOL, image_size, image_size, 3), dtype=np.uint8)
    with DatasetWriter(directory, name="label_bench", protocols=protocols) as writer:
        for i in range(episodes):
            imgs = pool[(np.arange(frames) + int(rng.integers(_POOL))) % _POOL]
            proto = "sparse" if i % 2 == 0 else "dense"
            ann = {proto: _annotations(frames, protocols[proto])} if frames >= len(protocols[proto]) else {}
            writer.add(Episode(
                episode_id=f"{prefix}{i:05d}", task=TASK, fps=30.0, images={"top": imgs},
                joint_state=rng.normal(size=(frames, state_dim)).astype(np.float32),
                action=rng.normal(size=(frames, state_dim)).astype(np.float32), annotations=ann,
            ))
    return Path(directory)


# ---------------------------------------------------------------------------------------------
# Reward model (untrained)


def _tshirt_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location("_tshirt_sarm_config", REPO / "configs" / "tshirt_sarm.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def make_reward_model(args, clip_dir: Path):
    """The paper recipe (configs/tshirt_sarm.py) with its CLIP at `clip_dir`; sizes from args."""
    from sarm_jax.data.sampling import WindowSpec
    from sarm_jax.models import clip
    from sarm_jax.reward.model import RewardModel

    tshirt = _tshirt_module()
    c = tshirt.get_config()
    spec = clip.read_config(clip_dir)
    c.encoder.checkpoint = str(clip_dir)
    c.encoder.name = f"random-{args.clip}"
    c.encoder.embed_dim = spec.projection_dim
    c.encoder.image_size = spec.vision.image_size
    c.data.cache_dir = ""  # the paper config's default: beside each dataset
    c.model.num_layers, c.model.d_model, c.model.num_heads = args.layers, args.d_model, args.heads
    c.model.mlp_dim, c.model.head_dim = 4 * args.d_model, args.head_dim
    c.model.dtype = args.dtype
    c.train.progress = False  # no progress bars in the timed calls
    model = RewardModel(c, {"sparse": tshirt.SPARSE_SUBTASKS, "dense": tshirt.DENSE_SUBTASKS},
                        {"sparse": tshirt.SPARSE_REPORTED_PORTIONS, "dense": tshirt.DENSE_REPORTED_PORTIONS},
                        (TASK,), WindowSpec.from_config(c.window))
    w, d = model.spec.length, spec.projection_dim
    example = {
        "frames": np.zeros((1, w, len(c.data.cameras), d), np.float16), "text": np.zeros((1, d), np.float32),
        "text_id": np.zeros((1,), np.int32), "state": np.zeros((1, w, args.state_dim), np.float32),
        "mask": np.ones((1, w), bool), "protocol": np.zeros((1,), np.int32),
    }
    return model, model.create_learner(example, total_steps=1000)


# ---------------------------------------------------------------------------------------------
# Timed calls


def timed_label(model, learner, dataset: Path, name: str, batch: int, verbose: bool, cprofile: str = "") -> dict:
    """Wall clock of one `label_dataset` call, plus what it recorded (label json, cache stats).

    `cprofile`: write the main thread's cProfile of the call there (top functions by own and by
    cumulative time); the decode threads are not profiled, their cost shows as waits.
    """
    from sarm_jax.data.embeddings import EmbeddingCache, default_cache_root
    from sarm_jax.reward.labelling import label_dataset

    root = default_cache_root(dataset)
    before = {p: p.stat().st_mtime_ns for p in root.glob("*/index.json")} if root.exists() else {}
    out = io.StringIO()
    with contextlib.redirect_stdout(out) if not verbose else contextlib.nullcontext():
        prof = cProfile.Profile() if cprofile else None
        t0 = time.perf_counter()
        if prof is not None:
            prof.enable()
        path = label_dataset(model, learner, dataset, name=name, batch_size=batch)
        if prof is not None:
            prof.disable()
        wall = time.perf_counter() - t0
    if prof is not None:
        text = io.StringIO()
        for order in ("tottime", "cumulative"):
            pstats.Stats(prof, stream=text).sort_stats(order).print_stats(40)
        Path(cprofile).write_text(text.getvalue())
        print(f"    cProfile of {name} ({wall:.2f} s, profiled) written to {cprofile}", flush=True)
    info = json.loads(path.with_suffix(".json").read_text())
    indexes = sorted(root.glob("*/index.json"))
    if len(indexes) != 1:
        raise RuntimeError(f"{root}: expected one embedding cache, found {len(indexes)}")
    cache = EmbeddingCache.open(indexes[0].parent)
    rebuilt = before.get(indexes[0]) != indexes[0].stat().st_mtime_ns
    return {
        "wall_s": wall, "label_loop_s": float(info["seconds"]), "frames": int(info["frames"]),
        "label_during_build_s": float(info.get("seconds_during_build", 0.0)),
        "frames_during_build": int(info.get("frames_during_build", 0)),
        "heads": len(info["heads"]), "labels": path, "cache_rebuilt": rebuilt,
        "build_stats": dict(cache.build_stats), "encoded_frames": int(cache.build_stats["encoded_frames"]) if rebuilt else 0,
        "cache": indexes[0].parent,
    }


def decode_only(dataset: Path, thread_counts: list[int], process_counts: list[int] = ()) -> dict:
    """Frames/s of decoding every episode (array_record read, zstd, contiguous frames) as the
    cache build's decode pool does it, with each count of threads and of worker processes (the
    processes' figure includes starting the pool, printed apart): how far decoding scales."""
    import concurrent.futures

    from sarm_jax.data.allocator import retained_heap
    from sarm_jax.data.decode_pool import ProcessDecoder
    from sarm_jax.data.embeddings import _decode_contiguous
    from sarm_jax.data.rlds import EpisodeDataset

    ds = EpisodeDataset.open(dataset, quiet=True)
    frames = sum(int(ds.metadata(i)["num_frames"]) for i in range(len(ds)))
    res = {}
    for kind, counts in (("threads", thread_counts), ("processes", process_counts)):
        for n in counts:
            t0 = time.perf_counter()
            start = 0.0
            with retained_heap():
                if kind == "threads":
                    with concurrent.futures.ThreadPoolExecutor(n) as pool:
                        for _ in pool.map(lambda i: _decode_contiguous(ds, i), range(len(ds))):
                            pass
                else:
                    with ProcessDecoder(ds, n) as pool:
                        futures = [pool.submit(i) for i in range(len(ds))]
                        futures[0].result()
                        start = time.perf_counter() - t0
                        for f in futures[1:]:
                            f.result()
            seconds = time.perf_counter() - t0
            rate = frames / seconds
            res[f"decode_{n}_{kind}_frames_per_s"] = rate
            note = ""
            if kind == "processes":
                # The first episode waits for the pool start and a cold worker; the rest is the
                # rate a long build sees.
                rest = frames - int(ds.metadata(0)["num_frames"])
                res[f"decode_{n}_{kind}_after_first_frames_per_s"] = after = rest / max(seconds - start, 1e-9)
                note = f"; first episode after {start:.2f} s (pool start), then {after:,.0f} frames/s"
            print(f"decode only, {n:2d} {kind:9s}: {rate:9,.0f} frames/s ({len(ds)} episodes, {frames:,} frames{note})",
                  flush=True)
    return res


def clip_only(clip_dir: Path, batch: int, image_size: int, iters: int = 10) -> dict:
    """Frames/s of the CLIP image function alone at the cache build's batch, as load_frozen_encoder
    loads it (bf16 on GPU): on a device-resident batch (compute), from a numpy batch (plus the
    host-to-device copy), and the cache build's pattern (numpy in, one batch in flight, embeddings
    fetched): what the encode path can reach if decoding kept up."""
    import jax

    from sarm_jax.models import clip

    dtype = "bfloat16" if jax.default_backend() == "gpu" else "float32"
    enc = clip.load_encoder(clip_dir, dtype=dtype)
    rng = np.random.default_rng(0)
    host = [rng.integers(0, 255, (batch, image_size, image_size, 3), np.uint8) for _ in range(2)]
    dev = jax.device_put(host[0])
    fn = enc.image_fn(False)
    res = {f"clip_{batch}_device_frames_per_s": batch / _timed(fn, enc.params, dev, iters=iters),
           f"clip_{batch}_host_frames_per_s": batch / _timed(lambda x: fn(enc.params, x), host[0], iters=iters)}
    np.asarray(enc.encode_images(host[1]))
    t0 = time.perf_counter()
    prev = None
    for k in range(iters):
        out = enc.encode_images(host[k % 2])
        if prev is not None:
            np.asarray(prev, np.float32)
        prev = out
    np.asarray(prev, np.float32)
    res[f"clip_{batch}_pipeline_frames_per_s"] = batch * iters / (time.perf_counter() - t0)
    print(f"CLIP image function alone ({dtype}, batch {batch}): {res[f'clip_{batch}_device_frames_per_s']:,.0f}"
          f" frames/s on device-resident input, {res[f'clip_{batch}_host_frames_per_s']:,.0f} from numpy (with the"
          f" copy), {res[f'clip_{batch}_pipeline_frames_per_s']:,.0f} as the cache build calls it (one batch in"
          " flight)", flush=True)
    return res


def h2d_probe(batch: int, image_size: int, iters: int = 8) -> dict:
    """Frames/s of host-to-device copies of uint8 frame batches, the cache build's suspected limit:
    from pageable numpy memory (one thread, and 2 / 4 threads at once), through pinned host
    memory (the copy into it, then the transfer from it), and from a freshly mapped file on
    /dev/shm (what process decoding hands over: its pages are touched first by the copy)."""
    import concurrent.futures
    import mmap

    import jax

    dev = jax.devices()[0]
    frame_bytes = image_size * image_size * 3
    rng = np.random.default_rng(0)
    host = [rng.integers(0, 255, (batch, image_size, image_size, 3), np.uint8) for _ in range(4)]
    res: dict = {}

    def put(x, sharding=None):
        return jax.block_until_ready(jax.device_put(x, sharding) if sharding is not None else jax.device_put(x))

    def rate(name: str, seconds: float, n: int) -> None:
        res[f"h2d_{batch}_{name}_frames_per_s"] = v = n / seconds
        print(f"    {name:28s}: {v:9,.0f} frames/s ({v * frame_bytes / 1e9:5.1f} GB/s)", flush=True)

    print(f"host-to-device copies of uint8 batches of {batch} x {image_size}x{image_size}x3 ({dev.device_kind}):",
          flush=True)
    put(host[0])
    t0 = time.perf_counter()
    for k in range(iters):
        put(host[k % 2])
    rate("pageable, 1 thread", time.perf_counter() - t0, batch * iters)
    for threads in (2, 4):
        with concurrent.futures.ThreadPoolExecutor(threads) as pool:
            t0 = time.perf_counter()
            list(pool.map(lambda k: put(host[k % 4]), range(iters * threads)))
            rate(f"pageable, {threads} threads at once", time.perf_counter() - t0, batch * iters * threads)
    try:
        pinned = jax.sharding.SingleDeviceSharding(dev, memory_kind="pinned_host")
        on_dev = jax.sharding.SingleDeviceSharding(dev)
        staged = put(host[0], pinned)
        put(staged, on_dev)
        t0 = time.perf_counter()
        for k in range(iters):
            staged = put(host[k % 2], pinned)
        rate("into pinned host memory", time.perf_counter() - t0, batch * iters)
        t0 = time.perf_counter()
        for _ in range(iters):
            put(staged, on_dev)
        rate("pinned host to device", time.perf_counter() - t0, batch * iters)
    except Exception as e:  # a backend without pinned host memory
        print(f"    pinned host memory: not available ({type(e).__name__}: {e})", flush=True)
    shm = "/dev/shm" if os.path.isdir("/dev/shm") else None
    fd, name = tempfile.mkstemp(dir=shm)
    try:
        total = 0.0
        for k in range(iters):
            os.ftruncate(fd, 0)
            os.pwrite(fd, memoryview(host[k % 2]).cast("B"), 0)
            buf = mmap.mmap(fd, host[0].nbytes, prot=mmap.PROT_READ)
            view = np.frombuffer(buf, np.uint8).reshape(host[0].shape)
            t0 = time.perf_counter()
            copied = put(view)
            total += time.perf_counter() - t0
            del copied, view, buf  # not closed: on the CPU the "copy" may alias the mapping
        rate("fresh /dev/shm mapping", total, batch * iters)
    finally:
        os.close(fd)
        os.unlink(name)
    return res


class Budget:
    def __init__(self, seconds: float):
        self.start, self.seconds, self.skipped = time.perf_counter(), seconds, []

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def allows(self, what: str) -> bool:
        if self.seconds > 0 and self.elapsed() > self.seconds:
            self.skipped.append(what)
            return False
        return True


@contextlib.contextmanager
def persistent_compile_cache(directory: Path | None):
    """JAX's persistent compilation cache in `directory` for the block (None: unchanged);
    the process's previous settings are restored afterwards."""
    if directory is None:
        yield
        return
    import jax
    from jax.experimental.compilation_cache import compilation_cache as cc

    keys = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
            "jax_persistent_cache_min_entry_size_bytes")
    old = {k: getattr(jax.config, k) for k in keys}
    cc.reset_cache()
    jax.config.update("jax_compilation_cache_dir", str(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    try:
        yield
    finally:
        for k, v in old.items():
            jax.config.update(k, v)
        cc.reset_cache()


def _rate(n: float, seconds: float) -> float:
    return n / seconds if seconds > 0 else float("nan")


def _steady_of_medians(main: dict, warm: dict) -> float:
    """The two-point steady rate from the median wall clock of each dataset's runs."""
    return _rate(main["frames"] - warm["frames"], float(np.median(main["all_wall_s"]) - np.median(warm["all_wall_s"])))


def _walls(run: dict) -> str:
    return ", ".join(f"{t:.2f}" for t in run["all_wall_s"])


def _bench_setup(args, work: Path, batch: int):
    """The random CLIP directory and the SARM model to label with: (clip_dir, model, learner)."""
    from sarm_jax.reward.sarm_learner import count_params

    t0 = time.perf_counter()
    clip_dir = write_clip_dir(work / "clip", args.clip, args.seed)
    model, learner = make_reward_model(args, clip_dir)
    n_params = count_params(learner.params)
    print(f"setup: random {args.clip} CLIP at {clip_dir} + SARM {args.layers} layers x {args.d_model}"
          f" ({n_params / 1e6:.1f}M params, stage + subtask), {model.spec.observation_steps + 1} frames at gap"
          f" {model.spec.frame_gap}, heads {list(model.protocols)}, label batch {batch}, model dtype {args.dtype}"
          f" ({time.perf_counter() - t0:.1f} s)", flush=True)
    return clip_dir, model, learner


def _bench_datasets(args, budget: Budget, work: Path):
    """The warm-up dataset, and the main one where the budget leaves time to write it (else None)."""
    t0 = time.perf_counter()
    warm = write_bench_dataset(work / "warm", episodes=args.warmup_episodes, frames=args.frames,
                               image_size=args.image_size, state_dim=args.state_dim, seed=args.seed + 1,
                               prefix="warm")
    write_rate = args.warmup_episodes * args.frames / (time.perf_counter() - t0)
    n_warm = args.warmup_episodes * args.frames
    n_main = args.episodes * args.frames
    projected = n_main / write_rate
    main = None
    if budget.seconds <= 0 or budget.elapsed() + 1.5 * projected < budget.seconds:
        t0 = time.perf_counter()
        main = write_bench_dataset(work / "data", episodes=args.episodes, frames=args.frames,
                                   image_size=args.image_size, state_dim=args.state_dim, seed=args.seed)
        print(f"wrote (untimed) {args.episodes} x {args.frames} frames of {args.image_size}x{args.image_size}"
              f" in {time.perf_counter() - t0:.1f} s, plus a warm-up dataset of {n_warm} frames", flush=True)
    else:
        budget.skipped.append(f"the main dataset (writing it would take ~{projected:.0f} s)")
    return warm, main


def _probes(args, clip_dir: Path, main) -> dict:
    """The optional figures of the pipeline's parts: CLIP alone, host-to-device copies, decoding."""
    res = {}
    if args.clip_probe:
        for b in (512, 1024):  # build_cache's default batch, and twice it
            res.update(clip_only(clip_dir, b, args.image_size))
    if args.h2d_probe:
        res.update(h2d_probe(512, args.image_size))
    if main is not None and (args.decode_threads or args.decode_processes):
        res.update(decode_only(main, [int(x) for x in args.decode_threads.split(",") if x],
                               [int(x) for x in args.decode_processes.split(",") if x]))
    return res


def _label_runs(args, budget: Budget, model, learner, warm, main, batch: int) -> dict:
    """The fastest label_dataset run of each case the budget allows (cold, warm_encode,
    warm_cached on the warm-up dataset; encode, cached on the main one), with every run's wall
    clock in "all_wall_s"."""
    from sarm_jax.data.embeddings import default_cache_root

    runs = {}
    plan = [("cold", warm), ("warm_encode", warm), ("warm_cached", warm)]
    if main is not None:
        plan += [("encode", main), ("cached", main)]
    for tag, ds in plan:
        if not budget.allows(f"label_dataset {tag}"):
            continue
        # Every call is short next to its fixed costs: the fastest of a few runs keeps
        # the two-point steady figure from being noise.  Encode runs start without a
        # cache each time (the main dataset has none before its first).
        if tag.endswith("cached"):
            tries = [timed_label(model, learner, ds, f"bench_{tag}", batch, args.verbose)
                     for _ in range(args.cached_repeats)]
        elif tag == "cold":
            tries = [timed_label(model, learner, ds, f"bench_{tag}", batch, args.verbose)]
        else:
            tries = []
            for i in range(args.encode_repeats):
                shutil.rmtree(default_cache_root(ds), ignore_errors=True)
                profile = args.cprofile if tag == "encode" and i == 0 else ""
                tries.append(timed_label(model, learner, ds, f"bench_{tag}", batch, args.verbose, profile))
        runs[tag] = min(tries, key=lambda r: r["wall_s"])
        runs[tag]["all_wall_s"] = [r["wall_s"] for r in tries]
    return runs


def _report_case(res: dict, case: str, what: str, r: dict, w: dict | None, heads: int) -> None:
    """Prints and records (in `res`) the figures of the `case` run `r` ("encode" or "cached")
    and, against its warm-up run `w`, the two-point steady rate."""
    n = r["frames"]
    res.update({"frames": n, f"{case}_wall_s": r["wall_s"], f"{case}_frames_per_s": _rate(n, r["wall_s"]),
                f"{case}_frames_per_s_per_head": _rate(n * heads, r["wall_s"]),
                f"{case}_label_loop_s": r["label_loop_s"], f"{case}_encoded_frames": r["encoded_frames"],
                f"{case}_labels": str(r["labels"])})
    print(f"({'a' if case == 'encode' else 'b'}) {case:6s} end-to-end: {_rate(n, r['wall_s']):9,.0f} dataset frames/s"
          f" ({_rate(n * heads, r['wall_s']):9,.0f} per head); label_dataset wall clock {r['wall_s']:.2f} s"
          f" for {n:,} frames: {what}, with the call's fixed costs", flush=True)
    if w is not None and r["wall_s"] > w["wall_s"]:
        steady = (n - w["frames"]) / (r["wall_s"] - w["wall_s"])
        overhead = w["wall_s"] - w["frames"] / steady
        median = _steady_of_medians(r, w)
        res.update({f"{case}_steady_frames_per_s": steady, f"{case}_steady_frames_per_s_per_head": steady * heads,
                    f"{case}_fixed_s": overhead, f"{case}_steady_median_frames_per_s": median,
                    f"{case}_all_wall_s": r["all_wall_s"], f"warm_{case}_all_wall_s": w["all_wall_s"]})
        print(f"({'a' if case == 'encode' else 'b'}) {case:6s} steady:     {steady:9,.0f} dataset frames/s"
              f" ({steady * heads:9,.0f} per head) = ({n:,} - {w['frames']:,}) frames / ({r['wall_s']:.2f} -"
              f" {w['wall_s']:.2f}) s of wall clock, the fastest of {_walls(r)} and of {_walls(w)} s;"
              f" fixed cost per call {overhead:.2f} s; from the medians {median:,.0f}", flush=True)
    loop = r["label_loop_s"] + r["label_during_build_s"]
    res[f"{case}_label_during_build_s"] = r["label_during_build_s"]
    res[f"{case}_frames_during_build"] = r["frames_during_build"]
    print(f"    label json 'seconds' (labelling loop alone, both heads, incl. tracing the predict function):"
          f" {loop:.2f} s = {_rate(n, loop):,.0f} dataset frames/s ({_rate(n * heads, loop):,.0f} per head)",
          flush=True)
    if r["frames_during_build"]:
        print(f"    of which during the cache build (a background thread, overlapped with it):"
              f" {r['frames_during_build']:,} frames in {r['label_during_build_s']:.2f} s; after it"
              f" {r['label_loop_s']:.2f} s", flush=True)
    if case == "encode":
        bs = r["build_stats"]
        res.update(cache_build_s=bs["seconds"], cache_build_frames_per_s=bs["frames_per_s"])
        print(f"    cache build_stats: {bs['encoded_frames']:,} frames encoded in {bs['seconds']:.2f} s ="
              f" {bs['frames_per_s']:,.0f} frames/s (decode + CLIP + float16 memmap writes, incl. tracing);"
              f" main thread waited {bs.get('decode_wait_s', float('nan')):.2f} s for decoded episodes"
              f" ({bs.get('prefetch', '?')} decode {bs.get('decode', '?')}, {os.cpu_count()} CPUs) and"
              f" spent {bs.get('encode_s', float('nan')):.2f} s in encoder calls", flush=True)
    else:
        print(f"    cache untouched by this call: {not r['cache_rebuilt']} (frames encoded: {r['encoded_frames']})",
              flush=True)


def bench_dataset(args, budget: Budget) -> dict:
    own_tmp = not args.workdir
    base = Path(tempfile.mkdtemp(prefix="sarm_label_bench_")) if own_tmp else Path(args.workdir).expanduser()
    work = base / "sarm_label_bench"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    batch = _batches(args)[0]
    res: dict = {"frames": 0}
    try:
        clip_dir, model, learner = _bench_setup(args, work, batch)
        warm, main = _bench_datasets(args, budget, work)
        res.update(_probes(args, clip_dir, main))
        cc_dir = work / "jax_cache" if args.compile_cache else None
        with persistent_compile_cache(cc_dir):
            runs = _label_runs(args, budget, model, learner, warm, main, batch)
        heads = len(model.protocols)
        res["heads"] = heads
        if "cold" in runs:
            r = runs["cold"]
            res["first_call_s"] = r["wall_s"]
            print(f"first call (warm-up dataset, {args.warmup_episodes * args.frames} frames, compiles CLIP + both"
                  f" models): {r['wall_s']:.2f} s", flush=True)
        for case, what in (("encode", "decode + CLIP encoding of each frame once + cache write + labelling, both heads"),
                           ("cached", "labelling from the embedding cache, both heads")):
            if case in runs:
                _report_case(res, case, what, runs[case], runs.get(f"warm_{case}"), heads)
        for case, target in (("cached", TARGET_CACHED), ("encode", TARGET_ENCODED)):
            key = f"{case}_steady_frames_per_s" if f"{case}_steady_frames_per_s" in res else f"{case}_frames_per_s"
            if key in res:
                v = res[key]
                print(f"target {case}: {v:,.0f} dataset frames/s ({key.replace('_frames_per_s', '')}, both heads) vs"
                      f" {target:,}: {'meets' if v >= target else 'BELOW'}", flush=True)
        if args.keep:
            res["workdir"] = str(work)
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
            if own_tmp:
                shutil.rmtree(base, ignore_errors=True)
    return res


# ---------------------------------------------------------------------------------------------
# Forward pass alone on random arrays


def _timed(fn, *args, iters=20):
    import jax

    out = fn(*args)
    jax.block_until_ready(out)
    t0 = time.perf_counter()
    for _ in range(iters):
        out = fn(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / iters


def bench_arrays(args, budget: Budget) -> dict:
    import jax
    import jax.numpy as jnp

    from sarm_jax.models.precision import compute_dtype
    from sarm_jax.reward.sarm_learner import SARMLearner, make_optimizer, pad_priors

    dtype = compute_dtype(args.dtype)
    backbone = dict(d_model=args.d_model, num_layers=args.layers, num_heads=args.heads, mlp_dim=4 * args.d_model,
                    dropout=0.1, dtype=dtype)
    rng = np.random.default_rng(0)
    w, res = 9, {}
    for b in _batches(args):
        if not budget.allows(f"arrays batch {b}"):
            continue
        inputs = {
            "frames": jnp.asarray(rng.normal(size=(b, w, 1, 512)), dtype),
            "text": jnp.asarray(rng.normal(size=(b, 512)), dtype),
            "state": jnp.asarray(rng.normal(size=(b, w, args.state_dim)), jnp.float32),
            "mask": jnp.ones((b, w), bool),
            "protocol": jnp.zeros((b,), jnp.int32),
        }
        learner = SARMLearner.create(jax.random.PRNGKey(0), inputs, [5, 8], pad_priors([np.full(5, 0.2), np.full(8, 0.125)]),
                                     backbone, make_optimizer(5e-5, 1e-3, 100, 10, 1.0), args.head_dim)
        learner = learner.replace(opt_state=None)
        predict = jax.jit(lambda l, x: l.predict(x)["progress"][:, 8])
        dt = _timed(predict, learner, inputs, iters=args.iters)
        res[f"arrays_batch{b}_frames_per_s_per_head"] = b / dt
        print(f"arrays batch {b:5d}: {b / dt:10,.0f} frames/s per head, jitted forward on device-resident random"
              f" embeddings ({dt * 1e3:.2f} ms/batch; both heads: {b / dt / 2:,.0f} dataset frames/s)", flush=True)
    return res


def _batches(args) -> list[int]:
    default = "1024,4096" if args.source == "arrays" else "1024"
    out = [int(x) for x in (args.batch or default).split(",") if x]
    if args.source == "dataset" and len(out) != 1:
        raise SystemExit("--source=dataset takes one --batch (label_dataset's batch_size)")
    return out


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--source", choices=("arrays", "dataset"), default="arrays")
    ap.add_argument("--batch", default="", help="arrays: comma list (1024,4096); dataset: one (1024)")
    ap.add_argument("--layers", type=int, default=8)
    ap.add_argument("--d_model", type=int, default=768)
    ap.add_argument("--heads", type=int, default=12)
    ap.add_argument("--head_dim", type=int, default=512)
    ap.add_argument("--state_dim", type=int, default=14)
    ap.add_argument("--dtype", default="auto", help="model compute dtype: auto (bf16 on GPU), bfloat16, float32")
    ap.add_argument("--iters", type=int, default=20, help="arrays: timed calls per batch size")
    ap.add_argument("--clip", choices=("vit-b32", "tiny"), default="vit-b32")
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--frames", type=int, default=500, help="frames per episode")
    ap.add_argument("--image_size", type=int, default=224)
    ap.add_argument("--warmup-episodes", dest="warmup_episodes", type=int, default=1)
    ap.add_argument("--no-compile-cache", dest="compile_cache", action="store_false",
                    help="do not use JAX's persistent compilation cache (every call then recompiles)")
    ap.add_argument("--workdir", default="", help="parent of sarm_label_bench/ (default: a temporary directory)")
    ap.add_argument("--keep", action="store_true", help="keep the datasets, cache and labels")
    ap.add_argument("--budget-s", dest="budget_s", type=float, default=0.0, help="0: no limit")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--verbose", action="store_true", help="show label_dataset's own output")
    ap.add_argument("--cached-repeats", dest="cached_repeats", type=int, default=3,
                    help="dataset: runs of each cached labelling call; the fastest counts")
    ap.add_argument("--encode-repeats", dest="encode_repeats", type=int, default=3,
                    help="dataset: runs of each encode call (warm-up and main), each without a"
                         " cache; the fastest counts, the median-based figure is printed beside it")
    ap.add_argument("--decode-threads", dest="decode_threads", default="",
                    help="dataset: first time decoding the main dataset alone with these thread counts (1,4,15)")
    ap.add_argument("--decode-processes", dest="decode_processes", default="",
                    help="dataset: the same with these counts of worker processes (4,15)")
    ap.add_argument("--clip-probe", dest="clip_probe", action="store_true",
                    help="dataset: first time the CLIP image function alone at batches 512 and 1024")
    ap.add_argument("--h2d-probe", dest="h2d_probe", action="store_true",
                    help="dataset: first time host-to-device copies of frame batches (pageable, threads, pinned, mmap)")
    ap.add_argument("--cprofile", default="", help="dataset: write the main thread's cProfile of the timed"
                    " encode call to this file (its wall clock then includes the profiler's overhead)")
    args = ap.parse_args(argv)
    if args.source == "dataset" and args.episodes <= args.warmup_episodes:
        raise SystemExit(f"--episodes ({args.episodes}) must exceed --warmup-episodes ({args.warmup_episodes})")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    import jax

    budget = Budget(args.budget_s)
    dev = jax.devices()[0]
    print(f"device: {dev.platform} {dev.device_kind} x{jax.device_count()} | jax {jax.__version__} | source={args.source}"
          f" | model {args.layers} layers x {args.d_model}, {args.heads} heads, dtype {args.dtype}"
          + (f" | {args.episodes} x {args.frames} frames at {args.image_size}x{args.image_size}, clip={args.clip},"
             f" warm-up {args.warmup_episodes} episode(s), compile cache {'on' if args.compile_cache else 'off'}"
             if args.source == "dataset" else ""), flush=True)
    res = bench_arrays(args, budget) if args.source == "arrays" else bench_dataset(args, budget)
    if budget.skipped:
        print(f"not run (over --budget-s {args.budget_s:.0f}): " + "; ".join(budget.skipped), flush=True)
    res["skipped"] = list(budget.skipped)
    res["total_s"] = budget.elapsed()
    print(f"total {res['total_s']:.1f} s", flush=True)
    return res


if __name__ == "__main__":
    main()
    sys.exit(0)
