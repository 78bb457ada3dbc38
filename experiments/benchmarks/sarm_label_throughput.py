r"""SARM labelling throughput: frames/s of the jitted stage + subtask forward pass.

Command (GPU machine):
  python experiments/benchmarks/sarm_label_throughput.py --batch=1024,4096

Paper size (two 8 x 768 models), one window per frame (episode start + 8 frames; no rewind
slots when labelling), cached 512-d embeddings of the top camera + joint state.  Prints frames/s
for one protocol head; labelling both heads costs two passes.  With --clip it also times CLIP
ViT-B/32 encoding each frame once (the other 8 slots reuse cached embeddings of earlier frames),
i.e. the cost of labelling a dataset from pixels.  Target (issue 5): >= 20,000 frames/s from
cached embeddings, >= 10,000 frames/s including encoding.
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from sarm_jax.models.sarm_learner import SARMLearner, make_optimizer, pad_priors


def timed(fn, *args, iters=20):
    out = fn(*args)
    jax.block_until_ready(out)
    t0 = time.perf_counter()
    for _ in range(iters):
        out = fn(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / iters


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", default="1024,4096")
    ap.add_argument("--layers", type=int, default=8)
    ap.add_argument("--dtype", default="bfloat16")
    ap.add_argument("--clip", action="store_true")
    args = ap.parse_args()
    dtype = jnp.dtype(args.dtype)
    print(f"devices: {jax.devices()}  dtype={dtype.name}")
    backbone = dict(d_model=768, num_layers=args.layers, num_heads=12, mlp_dim=3072, dropout=0.1, dtype=dtype)
    rng = np.random.default_rng(0)
    w = 9
    for b in [int(x) for x in args.batch.split(",")]:
        inputs = {
            "frames": jnp.asarray(rng.normal(size=(b, w, 1, 512)), dtype),
            "text": jnp.asarray(rng.normal(size=(b, 512)), dtype),
            "state": jnp.asarray(rng.normal(size=(b, w, 14)), jnp.float32),
            "mask": jnp.ones((b, w), bool),
            "protocol": jnp.zeros((b,), jnp.int32),
        }
        learner = SARMLearner.create(jax.random.PRNGKey(0), inputs, [5, 8], pad_priors([np.full(5, 0.2), np.full(8, 0.125)]),
                                     backbone, make_optimizer(5e-5, 1e-3, 100, 10, 1.0))
        learner = learner.replace(opt_state=None)
        predict = jax.jit(lambda l, x: l.predict(x)["progress"][:, 8])
        dt = timed(predict, learner, inputs)
        print(f"batch {b:5d}: {b / dt:10.0f} frames/s from cached embeddings ({dt * 1e3:.2f} ms/batch)", flush=True)
        if args.clip:
            from sarm_jax.models import clip

            spec = clip.vit_b32_config() if not callable(getattr(clip, "vit_b32_spec", None)) else clip.vit_b32_spec()
            enc = clip.CLIPEncoder.random(spec, dtype=dtype) if hasattr(clip.CLIPEncoder, "random") else None
            if enc is None:
                print("  (clip encoder timing skipped: no random-weights constructor)")
                continue
            images = jnp.asarray(rng.integers(0, 255, (b, 224, 224, 3)), jnp.uint8)

            def both(l, x, imgs):
                e = enc.encode_images(imgs)
                x = dict(x, frames=x["frames"].at[:, -1, 0].set(e.astype(x["frames"].dtype)))
                return l.predict(x)["progress"][:, 8]

            dt2 = timed(jax.jit(both), learner, inputs, images)
            print(f"batch {b:5d}: {b / dt2:10.0f} frames/s including CLIP encoding of each frame once", flush=True)


if __name__ == "__main__":
    main()
