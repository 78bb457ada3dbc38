"""Parameters stored as one flat vector, viewed as their pytree inside the jitted step.

A training step on a GPU at small batch is bound by per-tensor work outside the matrix
products: the optimizer touches ~200 tensors per model, each its own kernels.  Keeping the
parameters (and so the gradients and the AdamW moments) as one vector turns the whole update
into a few large elementwise kernels.  Unlike `optax.flatten`, nothing is concatenated or split
per step besides the gradient itself: the model reads its tensors as slices of the vector
(`jnp.split`, whose transpose is a single concatenate of the gradients), and XLA fuses each
slice into the cast to the compute dtype that happens anyway.

`FlatLayout` is hashable and equal for equal parameter structures, so learners created twice
with the same model share compiled functions.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class FlatLayout:
    treedef: Any
    shapes: tuple[tuple[int, ...], ...]
    dtype: str

    @classmethod
    def of(cls, tree) -> "FlatLayout":
        leaves, treedef = jax.tree.flatten(tree)
        dtypes = sorted({str(jnp.asarray(x).dtype) for x in leaves})
        if len(dtypes) != 1:
            raise ValueError(f"a flat parameter vector needs one dtype for every parameter, got {dtypes}")
        return cls(treedef, tuple(tuple(int(d) for d in np.shape(x)) for x in leaves), dtypes[0])

    @property
    def size(self) -> int:
        return int(sum(int(np.prod(s)) for s in self.shapes))

    def ravel(self, tree) -> jax.Array:
        leaves, treedef = jax.tree.flatten(tree)
        if treedef != self.treedef:
            raise ValueError(f"parameter tree does not match the flat layout: got {treedef}, expected {self.treedef}")
        return jnp.concatenate([jnp.ravel(jnp.asarray(x, self.dtype)) for x in leaves])

    def unravel(self, flat: jax.Array):
        if flat.shape != (self.size,):
            raise ValueError(f"flat parameter vector of shape {flat.shape}, expected ({self.size},)")
        offsets = np.cumsum([int(np.prod(s)) for s in self.shapes])[:-1]
        parts = jnp.split(flat, offsets)
        return jax.tree.unflatten(self.treedef, [p.reshape(s) for p, s in zip(parts, self.shapes)])


@dataclasses.dataclass(frozen=True)
class PairedLayout:
    """A flat layout of {a: A, b: B} in which A[key] and B[key] (two sub-models of one design,
    e.g. the stage and subtask backbones) are stored side by side, tensor by tensor.

    A step that runs both sub-models as one vmapped computation reads each stacked [2, ...]
    tensor as one contiguous slice of the vector, and its gradient lands there as it is: no
    per-step stacking of the parameters, no slicing of their gradients apart.  `ravel` and
    `unravel` take and give the ordinary {a: A, b: B} tree, so checkpoints and the per-tensor
    code paths see no difference."""

    inner: FlatLayout  # of {"pair": A[key] and B[key] stacked, a: A without key, b: B without key}
    treedef: Any  # of the ordinary tree
    names: tuple[str, str]
    key: str

    @classmethod
    def of(cls, tree, names: tuple[str, str], key: str) -> "PairedLayout":
        return cls(FlatLayout.of(cls._pair(tree, names, key)), jax.tree.structure(tree), tuple(names), key)

    @staticmethod
    def _pair(tree, names, key):
        a, b = dict(tree[names[0]]), dict(tree[names[1]])
        pa, pb = a.pop(key), b.pop(key)
        if jax.tree.structure(pa) != jax.tree.structure(pb):
            raise ValueError(f"{names[0]}[{key!r}] and {names[1]}[{key!r}] differ in structure; "
                             "a paired layout needs two sub-models of one design")
        return {"pair": jax.tree.map(lambda x, y: jnp.stack([jnp.asarray(x), jnp.asarray(y)]), pa, pb),
                names[0]: a, names[1]: b}

    @property
    def size(self) -> int:
        return self.inner.size

    @property
    def dtype(self) -> str:
        return self.inner.dtype

    def ravel(self, tree) -> jax.Array:
        if jax.tree.structure(tree) != self.treedef:
            raise ValueError(f"parameter tree does not match the flat layout: got {jax.tree.structure(tree)}, "
                             f"expected {self.treedef}")
        return self.inner.ravel(self._pair(tree, self.names, self.key))

    def unravel_pair(self, flat: jax.Array):
        """(the ordinary tree without `key` in either sub-model, the stacked [2, ...] `key` tree)."""
        paired = self.inner.unravel(flat)
        return {n: paired[n] for n in self.names}, paired["pair"]

    def unravel(self, flat: jax.Array):
        rest, pair = self.unravel_pair(flat)
        return {n: {**rest[n], self.key: jax.tree.map(lambda x: x[i], pair)} for i, n in enumerate(self.names)}


def store(params, flat: bool, pair: tuple[tuple[str, str], str] | None = None):
    """(stored parameters, layout): `params` as one vector and its layout, or unchanged and None.

    `pair` = ((a, b), key) stores params[a][key] and params[b][key] side by side (`PairedLayout`)."""
    if not flat:
        return params, None
    layout = FlatLayout.of(params) if pair is None else PairedLayout.of(params, *pair)
    return layout.ravel(params), layout


def param_tree(params, layout: FlatLayout | PairedLayout | None):
    """The parameter pytree of stored `params` (a flat vector when `layout` is set)."""
    return params if layout is None else layout.unravel(params)


def _is_flat(x, layout) -> bool:
    return hasattr(x, "shape") and tuple(x.shape) == (layout.size,) and str(x.dtype) == layout.dtype


def as_tree_layout(learner):
    """`learner` with its parameters and optimizer moments as per-tensor pytrees.

    The checkpoint layout: a checkpoint reads back the same whichever layout trained it (flat
    on a GPU, per tensor on the CPU)."""
    layout = getattr(learner, "layout", None)
    if layout is None:
        return learner
    opt_state = jax.tree.map(lambda x: layout.unravel(x) if _is_flat(x, layout) else x, learner.opt_state)
    return learner.replace(params=layout.unravel(learner.params), opt_state=opt_state, layout=None)


def as_layout(learner, layout: FlatLayout | PairedLayout | None):
    """A per-tensor `learner` (as `as_tree_layout` gives) stored in `layout` (None: unchanged)."""
    if layout is None:
        return learner
    if getattr(learner, "layout", None) is not None:
        raise ValueError("as_layout expects a per-tensor learner (see as_tree_layout)")
    is_params = lambda x: jax.tree.structure(x) == layout.treedef  # noqa: E731
    opt_state = jax.tree.map(lambda x: layout.ravel(x) if is_params(x) else x, learner.opt_state, is_leaf=is_params)
    return learner.replace(params=layout.ravel(learner.params), opt_state=opt_state, layout=layout)
