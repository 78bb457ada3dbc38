"""Reward-Aligned Behaviour Cloning (RA-BC): progress deltas, running statistics and weights.

The paper (Sec. "Reward-Aligned Behavior Cloning") turns the reward model's progress phi into a
per-item weight for the behaviour-cloning loss:

- Eq. 4, progress delta over one action chunk of length Delta: ``r_i = phi(t + Delta) - phi(t)``
  (`progress_deltas`, `progress_deltas_ragged`).
- Online running mean/std of the raw deltas by a numerically stable estimator (Welford), with the
  mean clamped at 0 (`welford_init`, `welford_update`, `welford_merge`, `welford_mean`,
  `welford_std`); `global_stats` gives the one-shot statistics over all frames instead (what
  LeRobot's implementation uses), for comparison.
- Eq. 6, soft weight: a linear ramp from ``mu - 2 sigma`` to ``mu + 2 sigma``; Eq. 7, prior
  overrides: weight 1 above ``kappa``, 0 for negative progress (`rabc_weights`).
- Eq. 5, the normalised weighted objective ``sum(w l) / (sum(w) + eps)`` (`weighted_loss`), which
  is the BC objective Eq. 3 when every weight is 1.

Every function takes numpy or jax arrays and returns the same kind. numpy inputs compute in
float64. jax inputs compute in the default float dtype (float32 unless ``jax_enable_x64`` is on)
and the functions trace under `jax.jit`. Input checks that need values (NaN progress, offsets) run
on concrete inputs only; traced inputs are not checked.

A typical training step, with ``state`` carried in the learner::

    state = welford_update(state, r)                       # r: this batch's deltas (Eq. 4)
    w = rabc_weights(r, welford_mean(state), welford_std(state), kappa)   # Eq. 6-7
    loss = weighted_loss(per_item_loss, w)                 # Eq. 5
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


# --------------------------------------------------------------------------------------------
# numpy / jax dispatch


def _is_jax(*xs) -> bool:
    return any(isinstance(leaf, jax.Array) for x in xs for leaf in jax.tree.leaves(x))


def _backend(*xs):
    """(array module, float dtype) for these inputs: jax if any of them is a jax array."""
    if _is_jax(*xs):
        return jnp, jax.dtypes.canonicalize_dtype(np.float64)
    return np, np.dtype(np.float64)


def _concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _check_delta(delta) -> int:
    if isinstance(delta, (bool, np.bool_)) or not isinstance(delta, (int, np.integer)) or delta < 1:
        raise ValueError(f"delta (the action-chunk length in frames) must be a positive int, got {delta!r}")
    return int(delta)


# --------------------------------------------------------------------------------------------
# Eq. 4: progress deltas


def progress_deltas(progress, delta: int):
    """Per-frame progress delta over one action chunk (paper Eq. 4) for equal-length episodes.

    ``r_t = phi[min(t + delta, T - 1)] - phi[t]``: the progress gained by executing the chunk
    that starts at frame t. Near the episode end the target clamps to the last frame, so the final
    frame's delta is 0.

    Args:
      progress: per-frame progress phi, shape [T] (one episode) or [E, T] (E episodes of equal
        length T).
      delta: chunk length in frames (the paper: 25 actions); a positive int.

    Returns:
      deltas of the same shape as ``progress``.

    Raises:
      ValueError: if ``delta`` is not a positive int, ``progress`` is not 1-D or 2-D, or a frame
        has no label (NaN); the message names the first such frame (and episode). An unlabelled
        frame must never turn into a weight.
    """
    delta = _check_delta(delta)
    xp, f = _backend(progress)
    p = xp.asarray(progress, f)
    if p.ndim not in (1, 2):
        raise ValueError(f"progress must have shape [T] or [E, T], got shape {p.shape}")
    if _concrete(p):
        bad = np.argwhere(np.isnan(np.asarray(p)))
        if len(bad):
            where = f"frame {bad[0][0]}" if p.ndim == 1 else f"episode {bad[0][0]}, frame {bad[0][1]}"
            raise ValueError(f"progress is NaN (unlabelled) at {where}; {len(bad)} NaN frame(s) in all")
    t = p.shape[-1]
    target = xp.minimum(xp.arange(t) + delta, t - 1)
    return p[..., target] - p


def progress_deltas_ragged(progress, offsets, delta: int):
    """Progress deltas (paper Eq. 4) for concatenated episodes of different lengths.

    This is the layout that whole-dataset labelling writes: ``progress_<protocol>`` [N] holds all
    frames of all episodes back to back and ``offsets`` [E+1] marks where each episode starts
    (``offsets[0] == 0``, ``offsets[-1] == N``). Frame i of episode e gets
    ``phi[min(i + delta, offsets[e + 1] - 1)] - phi[i]``: the chunk never reaches into the next
    episode.

    Raises:
      ValueError: on a bad ``delta``, offsets that do not start at 0, decrease, or end elsewhere
        than N, or a NaN frame (the message names its global index, episode and frame in the
        episode).
    """
    delta = _check_delta(delta)
    xp, f = _backend(progress, offsets)
    p = xp.asarray(progress, f)
    if p.ndim != 1:
        raise ValueError(f"progress must be the concatenated per-frame array [N], got shape {p.shape}")
    off = xp.asarray(offsets)
    if off.ndim != 1 or off.shape[0] < 1:
        raise ValueError(f"offsets must have shape [E+1], got shape {off.shape}")
    n = p.shape[0]
    if _concrete(off):
        o = np.asarray(off)
        if o[0] != 0 or o[-1] != n or np.any(np.diff(o) < 0):
            raise ValueError(f"offsets must rise from 0 to N={n} without decreasing, got {o.tolist()[:8]}"
                             + ("..." if len(o) > 8 else ""))
    idx = xp.arange(n)
    episode = xp.searchsorted(off, idx, side="right") - 1
    if _concrete(p) and _concrete(off):
        bad = np.flatnonzero(np.isnan(np.asarray(p)))
        if len(bad):
            i = int(bad[0])
            e = int(np.asarray(episode)[i])
            raise ValueError(f"progress is NaN (unlabelled) at frame {i} (episode {e}, frame "
                             f"{i - int(np.asarray(off)[e])} of it); {len(bad)} NaN frame(s) in all")
    last = off[episode + 1] - 1
    return p[xp.minimum(idx + delta, last)] - p


# --------------------------------------------------------------------------------------------
# Welford running statistics


class WelfordState(NamedTuple):
    """Running count, mean and sum of squared deviations (M2) of the progress deltas.

    A pytree (NamedTuple), so it is carried through `jax.jit`/`lax.scan` and checkpointed with
    the learner. The count ``n`` is a float, never an int: Chan's merge multiplies two counts,
    which overflows int32 already at about 46,000 items per side. In float64 (numpy, or jax with
    x64) counts are exact up to 2**53; in float32 (jax default) they are exact up to 2**24
    (16.7M items) and, above that, still exact while the batch size is a multiple of the float
    spacing (for batches of 32: up to 2**29 items).
    """

    n: Any
    mean: Any
    m2: Any


def welford_init() -> WelfordState:
    """The empty state (n = mean = M2 = 0) as numpy float64 scalars; jax functions accept it."""
    z = np.zeros((), np.float64)
    return WelfordState(z, z, z)


def welford_merge(a: WelfordState, b: WelfordState) -> WelfordState:
    """Statistics of the union of two disjoint sets, by Chan et al.'s parallel formula.

    ``n = n_a + n_b``, ``mean = mean_a + d n_b / n``, ``M2 = M2_a + M2_b + d^2 n_a n_b / n``
    with ``d = mean_b - mean_a``. Merging per-device states gives the statistics of the global
    batch; merging with an empty state returns the other state.
    """
    xp, f = _backend(a, b)
    na, ma, qa = (xp.asarray(x, f) for x in a)
    nb, mb, qb = (xp.asarray(x, f) for x in b)
    n = na + nb
    frac_b = xp.where(n > 0, nb / xp.where(n > 0, n, 1), 0)
    d = mb - ma
    return WelfordState(n, ma + d * frac_b, qa + qb + d * d * na * frac_b)


def welford_update(state: WelfordState, values, mask=None) -> WelfordState:
    """Adds a batch of values (any shape, flattened) to the running statistics.

    The batch's own mean and M2 are computed in two passes and merged into ``state`` by
    `welford_merge`, which is as stable as one-at-a-time Welford and vectorises. Items where
    ``mask`` (same shape as ``values``) is False are left out, and their values are never read
    (they may be NaN).

    Raises:
      ValueError: if ``mask`` has another shape, or a counted value is NaN (concrete inputs).
    """
    xp, f = _backend(state, values, mask)
    v = xp.asarray(values, f).reshape(-1)
    if mask is None:
        m = xp.ones(v.shape, bool)
    else:
        m = xp.asarray(mask)
        if m.shape != xp.shape(values):
            raise ValueError(f"mask shape {m.shape} differs from values shape {xp.shape(values)}")
        m = m.reshape(-1).astype(bool)
    if _concrete(v) and _concrete(m) and np.isnan(np.asarray(v)[np.asarray(m)]).any():
        raise ValueError("welford_update got NaN values (unlabelled frames?) among the counted items")
    nb = m.sum().astype(f)  # integer count first: exact, then one rounding to float
    mean_b = xp.where(m, v, 0).sum() / xp.maximum(nb, 1)
    m2_b = xp.square(xp.where(m, v - mean_b, 0)).sum()
    return welford_merge(state, WelfordState(nb, mean_b, m2_b))


def welford_std(state: WelfordState):
    """Sample standard deviation ``sqrt(M2 / (n - 1))``; 0 while fewer than 2 items were seen."""
    xp, f = _backend(state)
    n, m2 = xp.asarray(state.n, f), xp.asarray(state.m2, f)
    return xp.where(n >= 2, xp.sqrt(xp.maximum(m2, 0) / xp.maximum(n - 1, 1)), 0)


def welford_mean(state: WelfordState):
    """The running mean clamped at 0, ``mu <- max(mu, 0)``, as the paper prescribes, so that
    early in training the weights are not centred on negative progress."""
    xp, f = _backend(state)
    return xp.maximum(xp.asarray(state.mean, f), 0)


def global_stats(deltas, mask=None) -> WelfordState:
    """Statistics over all frames at once (LeRobot's choice), for comparison with the paper's
    online statistics: compute the deltas of the whole dataset, call this once before training,
    and read `welford_mean` / `welford_std` of the result. Equal to one `welford_update` of the
    empty state with every delta."""
    return welford_update(welford_init(), deltas, mask)


# --------------------------------------------------------------------------------------------
# Eq. 5-7: weights and the weighted objective


def rabc_weights(deltas, mean, std, kappa, eps: float = 1e-6):
    """RA-BC weight per item from its progress delta (paper Eq. 6 and 7).

    ``soft = clip((r - (mu - 2 sigma)) / (4 sigma + eps), 0, 1)`` (Eq. 6), then (Eq. 7)
    ``w = 1`` if ``r > kappa``, ``soft`` if ``0 <= r <= kappa`` and ``0`` if ``r < 0``.

    ``mean`` is clamped at 0 here (``mu = max(mean, 0)``); the clamp is idempotent, so passing
    the raw running mean or `welford_mean` gives the same weights. ``std`` is the running sigma
    (`welford_std`), ``kappa > 0`` the progress a chunk needs to count as clearly good (see
    `auto_kappa`) and ``eps`` guards a zero sigma.

    Raises:
      ValueError: if a concrete ``kappa`` is not positive or a concrete delta is NaN.
    """
    xp, f = _backend(deltas, mean, std, kappa)
    r = xp.asarray(deltas, f)
    if _concrete(kappa) and not float(kappa) > 0:
        raise ValueError(f"kappa must be > 0, got {kappa!r}")
    if _concrete(r) and np.isnan(np.asarray(r)).any():
        raise ValueError("rabc_weights got NaN deltas (unlabelled frames?)")
    mu = xp.maximum(xp.asarray(mean, f), 0)
    sigma = xp.asarray(std, f)
    soft = xp.clip((r - (mu - 2 * sigma)) / (4 * sigma + eps), 0, 1)
    return xp.where(r > kappa, 1.0, xp.where(r >= 0, soft, 0.0)).astype(f)


def weighted_loss(losses, weights, eps: float = 1e-6):
    """The normalised RA-BC objective ``sum(w l) / (sum(w) + eps)`` (paper Eq. 5).

    ``losses`` are per-item losses (the paper first averages over the action chunk); ``weights``
    have the same shape. With every weight 1 this is the plain BC mean (Eq. 3) up to ``eps``;
    items of weight 0 contribute nothing and get zero gradient. Under jax the weights are
    constants of the objective (`lax.stop_gradient`).
    """
    xp, f = _backend(losses, weights)
    l = xp.asarray(losses)
    w = xp.asarray(weights, f)
    if l.shape != w.shape:
        raise ValueError(f"losses shape {l.shape} differs from weights shape {w.shape}")
    if xp is jnp:
        w = jax.lax.stop_gradient(w)
    return (w * l).sum() / (w.sum() + eps)


def auto_kappa(delta: int, successful_lengths, percentile: float = 5):
    """kappa = delta / L_p, with L_p the ``percentile``-th percentile of successful episode
    lengths (frames).

    Progress rises from 0 to 1 over a successful episode of length L, so a chunk of ``delta``
    frames gains about ``delta / L``. Taking L at the 5th percentile (the fastest 5% of
    demonstrations) gives every chunk that progresses at least as fast as those weight 1 under
    Eq. 7. The paper's kappa = 0.01 with delta = 25 at 30 fps is L = 2500 frames, about 83 s; on
    episodes a few seconds long the same rule gives a far larger kappa.

    Raises:
      ValueError: on a bad ``delta``, no lengths, a non-positive length or a percentile outside
        [0, 100].
    """
    delta = _check_delta(delta)
    xp, f = _backend(successful_lengths)
    lengths = xp.asarray(successful_lengths, f).reshape(-1)
    if lengths.shape[0] == 0:
        raise ValueError("auto_kappa needs at least one successful episode length")
    if not 0 <= percentile <= 100:
        raise ValueError(f"percentile must lie in [0, 100], got {percentile!r}")
    if _concrete(lengths) and not (np.asarray(lengths) > 0).all():
        raise ValueError("successful episode lengths must be positive")
    return delta / xp.percentile(lengths, percentile)


def weight_stats(weights) -> dict:
    """Summary of a batch's RA-BC weights, for logging.

    Returns a dict with ``weight_mean``, ``weight_frac_zero`` (fraction exactly 0: negative
    progress or the bottom of the ramp), ``weight_frac_one`` (fraction exactly 1) and
    ``effective_batch_size`` ``(sum w)^2 / sum w^2`` (the batch size when all weights are
    equal and nonzero, 0 when all are zero).
    """
    xp, f = _backend(weights)
    w = xp.asarray(weights, f).reshape(-1)
    s, s2 = w.sum(), xp.square(w).sum()
    return {
        "weight_mean": w.mean(),
        "weight_frac_zero": (w == 0).mean(dtype=f),
        "weight_frac_one": (w == 1).mean(dtype=f),
        "effective_batch_size": xp.where(s2 > 0, s * s / xp.where(s2 > 0, s2, 1), 0),
    }
