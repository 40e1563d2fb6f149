"""Fused MLP stacks: every layer of one or more ELU MLPs on the same input in one Pallas kernel.

XLA runs an MLP as one matmul kernel per layer plus elementwise kernels, and writes every hidden
activation to device memory and reads it back. `fused_mlp` keeps a tile of rows on chip through
all the layers: one kernel launch per call, the weights read from cache, the activations never
leaving the SM. It is what the planner's ``kernel='pallas'`` uses for the Dreamer's dynamics + reward
networks (one kernel for both: they share the input) and the cloned policy, the per-step work of the
dreams (issue 15: fewer, larger kernels per dependent model step).

`pack` pads a flax `networks.MLP`'s Dense layers once (per plan call, outside the loops) to the
kernel's blocks: every width to a multiple of `CHUNK` (64) or, below it, to a power of two >= 16 (the
Triton matmul's smallest side). Padded input columns meet zero weight rows, padded hidden units are
ELU(0) = 0, padded output columns are cut off, so the result is the MLP's exactly (up to the matmul's
summation order). Each layer is computed as CHUNK x CHUNK blocks: a layer's output blocks are the next
layer's input blocks, so no activation is ever sliced or concatenated in registers.

On a GPU the kernel compiles through Triton; elsewhere (CPU) it runs in Pallas' interpreter, slowly:
the CPU path exists to test it against the XLA MLP (tests/test_fused_mlp.py), not to plan with.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct
from jax.experimental import pallas as pl

CHUNK = 64
"""The side of every matmul block (rows of a layer's input and columns of its output)."""


def padded(n: int) -> int:
    """A width's padded size: a multiple of `CHUNK`, or below it a power of two >= 16."""
    if n > CHUNK:
        return -(-n // CHUNK) * CHUNK
    return max(16, 1 << (n - 1).bit_length())


def _blocks(n: int) -> list[tuple[int, int]]:
    """(start, size) of the blocks of a padded width."""
    return [(s, min(CHUNK, n - s)) for s in range(0, n, CHUNK)]


@struct.dataclass
class Packed:
    """One MLP's layers, padded: kernels [in_p, out_p] and biases [1, out_p], and its true output width."""

    layers: tuple[tuple[jax.Array, jax.Array], ...]
    out: int = struct.field(pytree_node=False)


def pack(mlp_params: dict, dtype=None) -> Packed:
    """A flax `networks.MLP`'s parameters (``{"params": {"Dense_0": ...}}``) padded for `fused_mlp`,
    the kernels in ``dtype`` (default: theirs; the biases stay float32)."""
    p = mlp_params["params"]
    n = len(p)
    layers = []
    for i in range(n):
        k, b = p[f"Dense_{i}"]["kernel"], p[f"Dense_{i}"]["bias"]
        fi, fo = k.shape
        k = jnp.pad(k, ((0, padded(fi) - fi), (0, padded(fo) - fo)))
        b = jnp.pad(b.astype(jnp.float32), (0, padded(fo) - fo))[None]
        layers.append((k.astype(dtype or k.dtype), b))
    return Packed(tuple(layers), int(p[f"Dense_{n - 1}"]["kernel"].shape[1]))


def _elu(x):
    return jnp.where(x > 0, x, jnp.exp(jnp.minimum(x, 0.0)) - 1.0)


def _kernel(shapes, x_ref, *refs):
    """One tile of rows through every MLP: ``shapes`` = per MLP, the padded widths (in, h1, ..., out)."""
    n_w = sum(2 * (len(s) - 1) for s in shapes)
    w_refs, o_refs = refs[:n_w], refs[n_w:]
    x_blocks = [x_ref[:, pl.ds(s, c)] for s, c in _blocks(shapes[0][0])]
    at = 0
    for widths, o_ref in zip(shapes, o_refs):
        h = x_blocks
        for layer in range(len(widths) - 1):
            w_ref, b_ref = w_refs[at], w_refs[at + 1]
            at += 2
            last = layer == len(widths) - 2
            out = []
            for ns, nc in _blocks(widths[layer + 1]):
                acc = jnp.zeros((h[0].shape[0], nc), jnp.float32) + b_ref[:, pl.ds(ns, nc)]
                for (ks, kc), hk in zip(_blocks(widths[layer]), h):
                    w = w_ref[pl.ds(ks, kc), pl.ds(ns, nc)]
                    acc = acc + jnp.dot(hk.astype(w.dtype), w, preferred_element_type=jnp.float32)
                out.append(acc if last else _elu(acc))
            h = out
        for (ns, nc), hn in zip(_blocks(widths[-1]), h):
            o_ref[:, pl.ds(ns, nc)] = hn.astype(o_ref.dtype)


def fused_mlp(
    x: jax.Array, mlps: tuple[Packed, ...], rows: int = 16, num_warps: int | None = None, interpret: bool | None = None
) -> tuple[jax.Array, ...]:
    """Every MLP in ``mlps`` (`pack`'s, same input width) on ``x`` [n, in] in one kernel: their outputs
    [n, out_i], in x's dtype. ``rows``: the tile of rows per program (a power of two >= 16); one
    robot's planner has ~530 rows a step, so 16 spreads them over ~34 of the GPU's SMs.
    ``num_warps``: Triton's per program (default rows / 8 within 4..16, so that a program's live
    activations, up to rows x 512 float32, stay near 128 registers a thread).
    ``interpret``: Pallas' interpreter instead of Triton (default: off a GPU)."""
    if rows < 16 or rows & (rows - 1):
        raise ValueError(f"fused_mlp rows must be a power of two >= 16, got {rows}")
    n, fin = x.shape
    shapes = tuple((m.layers[0][0].shape[0], *(k.shape[1] for k, _ in m.layers)) for m in mlps)
    if any(s[0] != shapes[0][0] for s in shapes) or padded(fin) != shapes[0][0]:
        raise ValueError(f"fused_mlp: input width {fin} does not match the packed layers' {[s[0] for s in shapes]}")
    if n == 0:
        return tuple(jnp.zeros((0, m.out), x.dtype) for m in mlps)
    n_p = -(-n // rows) * rows
    xp = jnp.pad(x, ((0, n_p - n), (0, shapes[0][0] - fin)))
    weights = [a for m in mlps for layer in m.layers for a in layer]
    full = lambda a: pl.BlockSpec(a.shape, lambda i: (0, 0))  # noqa: E731
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    kw = {}
    if not interpret:
        from jax.experimental.pallas import triton as plt

        warps = num_warps or max(4, min(16, rows // 8))
        kw["compiler_params"] = plt.CompilerParams(num_warps=warps, num_stages=1)
    outs = pl.pallas_call(
        lambda *refs: _kernel(shapes, *refs),
        out_shape=tuple(jax.ShapeDtypeStruct((n_p, s[-1]), x.dtype) for s in shapes),
        grid=(n_p // rows,),
        in_specs=[pl.BlockSpec((rows, shapes[0][0]), lambda i: (i, 0)), *(full(a) for a in weights)],
        out_specs=tuple(pl.BlockSpec((rows, s[-1]), lambda i: (i, 0)) for s in shapes),
        interpret=interpret,
        **kw,
    )(xp, *weights)
    return tuple(o[:n, : m.out] for o, m in zip(outs, mlps))
