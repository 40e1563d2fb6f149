"""Fused MLP stacks: every layer of one or more ELU MLPs on the same input in one Pallas kernel.

XLA runs an MLP as one matmul kernel per layer plus elementwise kernels. `fused_mlp` runs every
layer of every MLP given for a tile of rows in one program: one kernel launch per call instead of
about two per layer, which is what bounds the planner's single robot (issue 15: fewer, larger kernels
per dependent model step). It is what the planner's ``kernel='pallas'`` uses for the Dreamer's
dynamics + reward networks (one kernel for both: they share the input) and the cloned policy.

`pack` pads a flax `networks.MLP`'s Dense layers once (per plan call, outside the loops) to the
kernel's blocks: every width to a multiple of `CHUNK` (64) or, below it, to a power of two >= 16 (the
Triton matmul's smallest side). Padded input columns meet zero weight rows, padded hidden units are
ELU(0) = 0, padded output columns are cut off, so the result is the MLP's exactly (up to the matmul's
summation order). Three forms (`FORMS`, ``fused_mlp(form=)``):
- 'scratch' (default): each layer is a loop over ``block``-wide (default `CHUNK`) column blocks of its
  output, each a loop over the input's (one dot per layer in the compiled kernel, whose weight loads
  Triton pipelines); a layer's output for the tile goes to a scratch output in the weights' dtype (a
  few tens of KiB per program, but written out in full: for a fleet, as many bytes as XLA's
  activations) that the next layer reads after a barrier.
- 'resident': the hidden activations never leave the program: only the tile's input and outputs
  touch memory, with no scratch and no barrier. The layers go in pairs: a loop over the first
  layer's ``block``-wide output column blocks, each block's activation consumed at once by the second
  layer (added into its accumulator, the one value the loop carries); an odd last layer is one dot.
  The paper's [512, 256, 128] networks are two such loops each (4 dots in the compiled kernel per
  network, where session 56's first kernel unrolled every 64 x 64 block into 100 dots for the pair
  and took minutes to compile). A program holds its tile's input and one accumulator (for the paper's
  networks, rows x 256 float32).
- 'split': for one robot, where the other forms' programs each read every weight (one robot's ~530
  rows make only a few tiles) and the step is bound by one SM's weight reads. The weights are split
  across programs instead: each pair of layers is one kernel over (row tiles) x (the first layer's
  ``block``-wide column blocks). Program (i, j) computes its block t_j = elu(h @ wa[:, j] + ba[j]) and
  writes t_j @ wb[j, :], its share of the second layer's pre-activation, as float32 partial sums
  [blocks, rows, width]; the next kernel (or, after the last layer, XLA in the caller's fusion) adds
  them up with the bias. So each program reads 1 / blocks of the pair's weights, and an MLP is one
  kernel per pair (the paper's networks: 2), MLPs of one shape sharing it (a third grid axis: the
  dynamics and reward networks), with the partial sums between the kernels in memory. That is
  negligible for one robot but a fleet's activations times the block count: the form was built for
  the latency-bound single robot. Measured there it does not pay: on one H200 (session 71, float32,
  16 rows) its dreamed step took 438 us against XLA's 46.8 and the resident form's 89.5, not yet
  profiled (docs/planner.md).

`rollout` is the planner's 'horizon' form (``PlannerConfig.kernel_form``, session 71): not one MLP
call but a whole dreamed horizon in one kernel. The rows of one dream are independent until its
elites are ranked, so each program takes its tile of rows through all H steps (the cloned policy on
the policy rows' tiles, then the dynamics, each network `_resident_mlp`), the dreamed state held in
the program. A plan's dependent model steps become one launch per dream instead of two per step.
The reward network is off that chain (nothing in the dream depends on it): the planner runs it after
the kernel on every step's rows at once. The command and last-action slots are written in the kernel
as o * keep + fill and o * keep_la + a @ place + c_la (the planner's `planner.slot_writes`). The
actions live in the dynamics input's action columns of the padded observation (the Go1's 45 + 12 fit
64), so the dynamics input needs no concatenation (`shifted` writes the policy's outputs there).

On a GPU the kernel compiles through Triton; elsewhere (CPU) it runs in Pallas' interpreter, slowly:
the CPU path exists to test it against the XLA MLP (tests/test_fused_mlp.py), not to plan with.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct
from jax.experimental import pallas as pl

from piploco.config import FUSED_CHUNK, FUSED_FORMS, is_block, is_row_tile

FORMS = FUSED_FORMS
"""`fused_mlp`'s kernel forms (the module docstring)."""

CHUNK = FUSED_CHUNK
"""The unit of the padded widths, and the default side of every matmul block (rows of a layer's
input and columns of its output; `fused_mlp`'s ``block``, checked by `config.is_block`)."""


def padded(n: int) -> int:
    """A width's padded size: a multiple of `CHUNK`, or below it a power of two >= 16."""
    if n > CHUNK:
        return -(-n // CHUNK) * CHUNK
    return max(16, 1 << (n - 1).bit_length())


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


def _dot(h, w):
    """h @ w with h cast to w's dtype (the weights' dtype is the compute dtype), accumulated in float32."""
    return jnp.dot(h.astype(w.dtype), w, preferred_element_type=jnp.float32)


def _chunk(width: int, block: int) -> int:
    """The block side along a padded width: the largest divisor of it that divides ``block`` (a
    multiple of `CHUNK`, as every padded width above `CHUNK` is), or the whole width up to `CHUNK`."""
    return width if width <= CHUNK else math.gcd(width, block)


def _layer(in_ref, w_ref, b_ref, out_ref, act: bool, block: int) -> None:
    """out = act(in @ w + b) for one tile of rows, block by block: a loop over the output's column
    blocks, each a loop over the input's (scf.for loops: Triton compiles one dot per layer, not one
    per block, and pipelines the weight loads)."""
    (rows, k_w), n_w = in_ref.shape, w_ref.shape[1]
    kc, nc = _chunk(k_w, block), _chunk(n_w, block)

    def column(j, carry):
        cols = pl.ds(pl.multiple_of(j * nc, nc), nc)

        def add_block(k, acc):
            ks = pl.ds(pl.multiple_of(k * kc, kc), kc)
            return acc + _dot(in_ref[:, ks], w_ref[ks, cols])

        acc = jax.lax.fori_loop(0, k_w // kc, add_block, jnp.zeros((rows, nc), jnp.float32) + b_ref[:, cols])
        out_ref[:, cols] = (_elu(acc) if act else acc).astype(out_ref.dtype)
        return carry

    jax.lax.fori_loop(0, n_w // nc, column, 0)


def _kernel(depths, block, barrier, x_ref, *refs):
    """One tile of rows through every MLP (``depths``: their layer counts). ``refs``: every MLP's
    (kernel, bias) refs, then their outputs, then their hidden activations (per MLP and hidden layer:
    this tile's rows, written by one layer and read by the next after a barrier)."""
    n_w, n_out = 2 * sum(depths), len(depths)
    w_refs, o_refs, h_refs = refs[:n_w], refs[n_w : n_w + n_out], refs[n_w + n_out :]
    at = hid = 0
    for depth, o_ref in zip(depths, o_refs):
        src = x_ref
        for layer in range(depth):
            last = layer == depth - 1
            dst = o_ref if last else h_refs[hid]
            _layer(src, w_refs[at], w_refs[at + 1], dst, not last, block)
            at += 2
            if not last:
                hid += 1
                barrier()  # the layer's stores seen by every thread of the program before the next reads
            src = dst


def _pair(h, wa_ref, ba_ref, wb_ref, bb_ref, block: int):
    """Two layers, a and b, on a tile's input h [rows, k] without a's output leaving the program: a
    loop over a's ``block``-wide output column blocks t_j = elu(h @ wa[:, j] + ba[j]), each added
    into b's accumulator as t_j @ wb[j, :]. Returns b's pre-activation [rows, b's width], float32."""
    width = wa_ref.shape[1]
    nc = _chunk(width, block)
    h = h.astype(wa_ref.dtype)  # once, outside the loop

    def column(j, acc):
        cols = pl.ds(pl.multiple_of(j * nc, nc), nc)
        t = _elu(_dot(h, wa_ref[:, cols]) + ba_ref[:, cols])
        return acc + _dot(t, wb_ref[cols, :])

    init = jnp.zeros((h.shape[0], wb_ref.shape[1]), jnp.float32) + bb_ref[...]
    return jax.lax.fori_loop(0, width // nc, column, init)


def _resident_mlp(h, layers, block: int):
    """One MLP on a tile's rows h with its hidden activations held in the program: layers in pairs
    (`_pair`: the first's output consumed block by block by the second), an odd last layer as one
    dot. ``layers``: its (kernel, bias) refs. Returns the output pre-activation, float32."""
    depth, i = len(layers), 0
    while i < depth:
        if i + 1 < depth:
            h = _pair(h, *layers[i], *layers[i + 1], block)
            i += 2
        else:
            w_ref, b_ref = layers[i]
            h = _dot(h, w_ref[...]) + b_ref[...]
            i += 1
        if i < depth:
            h = _elu(h)
    return h


def _layer_refs(refs, depth: int, at: int) -> list:
    """``depth`` (kernel, bias) ref pairs from ``refs[at:]``."""
    return [refs[at + 2 * i : at + 2 * i + 2] for i in range(depth)]


def _resident_kernel(depths, block, x_ref, *refs):
    """One tile of rows through every MLP, its hidden activations held in the program (the
    'resident' form, `_resident_mlp`). ``refs``: every MLP's (kernel, bias) refs, then their
    outputs."""
    n_w = 2 * sum(depths)
    w_refs, o_refs = refs[:n_w], refs[n_w:]
    at = 0
    for depth, o_ref in zip(depths, o_refs):
        o_ref[...] = _resident_mlp(x_ref[...], _layer_refs(w_refs, depth, at), block).astype(o_ref.dtype)
        at += 2 * depth


def _split_body(n_parts: int, pair: bool, *refs) -> None:
    """One program of a 'split' layer call for one MLP: its input is the tile's rows (``n_parts`` 0)
    or the previous call's ``n_parts`` partial sums and bias, summed, biased and activated here.
    ``pair``: the refs are the first layer's column block (kernel, bias) and the second's matching row
    block, and the output is that block's share of the second layer's pre-activation; otherwise one
    layer's whole kernel, and its pre-activation without the bias."""
    if n_parts:
        p_refs, bp_ref, refs = refs[:n_parts], refs[n_parts], refs[n_parts + 1 :]
        h = _elu(sum((r[...] for r in p_refs[1:]), p_refs[0][...]) + bp_ref[...])
    else:
        (x_ref, *refs) = refs
        h = x_ref[...]
    if pair:
        wa_ref, ba_ref, wb_ref, o_ref = refs
        o_ref[...] = _dot(_elu(_dot(h, wa_ref[...]) + ba_ref[...]), wb_ref[...])
    else:
        w_ref, o_ref = refs
        o_ref[...] = _dot(h, w_ref[...])


def _split_kernel(bodies: tuple[tuple[int, bool, int], ...], *refs) -> None:
    """One program of a 'split' layer call over several MLPs (the grid's third axis: which MLP):
    ``bodies`` has each MLP's (n_parts, pair, input ref count); ``refs``: every MLP's inputs, then
    every MLP's output. A program runs its own MLP's `_split_body` and stores only that output."""
    n = len(bodies)
    ins, outs, at = refs[:-n], refs[-n:], 0
    for k, (n_parts, pair, count) in enumerate(bodies):
        body = functools.partial(_split_body, n_parts, pair, *ins[at : at + count], outs[k])
        at += count
        if n == 1:
            body()
        else:
            pl.when(pl.program_id(2) == k)(body)


class _Stage(NamedTuple):
    """One MLP's share of a 'split' call: its operands and their BlockSpecs, its first layer's column
    block count (the grid's second axis), its output width, the layers it consumes, the output's bias
    (added by the next call), and `_split_body`'s n_parts and pair."""

    args: list
    specs: list
    blocks: int
    width: int
    layers: int
    bias: jax.Array
    n_parts: int
    pair: bool


def _split_blocks(mlp: Packed, block: int) -> tuple[int, ...]:
    """An MLP's 'split' calls, as each call's column block count (1 for an odd last layer)."""
    layers = mlp.layers
    return tuple(
        layers[i][0].shape[1] // _chunk(layers[i][0].shape[1], block) if i + 1 < len(layers) else 1
        for i in range(0, len(layers), 2)
    )


def _split_stage(parts, layers, xp, rows: int, block: int) -> _Stage:
    """One MLP's next 'split' call on ``layers`` (those left). ``parts``: the previous call's partial
    sums and bias, or None for the first call, on the padded rows ``xp``."""
    if parts is None:
        args, specs, n_parts = [xp], [pl.BlockSpec((rows, xp.shape[1]), lambda r, j, m: (r, 0))], 0
    else:
        (p, bias) = parts
        n_parts, width = p.shape[0], p.shape[2]
        args = [p] * n_parts + [bias]
        specs = [pl.BlockSpec((None, rows, width), lambda r, j, m, k=k: (k, r, 0)) for k in range(n_parts)]
        specs.append(pl.BlockSpec(bias.shape, lambda r, j, m: (0, 0)))
    if len(layers) > 1:
        (wa, ba), (wb, bias) = layers[:2]
        nc = _chunk(wa.shape[1], block)
        args += [wa, ba, wb]
        specs += [
            pl.BlockSpec((wa.shape[0], nc), lambda r, j, m: (0, j)),
            pl.BlockSpec((1, nc), lambda r, j, m: (0, j)),
            pl.BlockSpec((nc, wb.shape[1]), lambda r, j, m: (j, 0)),
        ]
        return _Stage(args, specs, wa.shape[1] // nc, wb.shape[1], 2, bias, n_parts, True)
    (w, bias) = layers[0]
    args.append(w)
    specs.append(pl.BlockSpec(w.shape, lambda r, j, m: (0, 0)))
    return _Stage(args, specs, 1, w.shape[1], 1, bias, n_parts, False)


def _split_mlps(xp: jax.Array, mlps: tuple[Packed, ...], rows: int, block: int, call: dict) -> list[jax.Array]:
    """Packed MLPs on the padded rows ``xp`` in the 'split' form (the module docstring): one
    pallas_call per pair of layers (and one for an odd last layer), float32 partial sums between
    them. MLPs whose calls split into the same block counts (one depth and widths alike: the dynamics
    and reward networks) share each call, the MLP a third grid axis; others run one chain each.
    Returns each padded output, float32."""
    if len({_split_blocks(m, block) for m in mlps}) > 1:
        return [_split_mlps(xp, (m,), rows, block, call)[0] for m in mlps]
    n_p, parts, at = xp.shape[0], [None] * len(mlps), 0
    while at < len(mlps[0].layers):
        stages = [_split_stage(p, m.layers[at:], xp, rows, block) for p, m in zip(parts, mlps)]
        outs = pl.pallas_call(
            functools.partial(_split_kernel, tuple((st.n_parts, st.pair, len(st.args)) for st in stages)),
            out_shape=[jax.ShapeDtypeStruct((st.blocks, n_p, st.width), jnp.float32) for st in stages],
            grid=(n_p // rows, stages[0].blocks, len(mlps)),
            in_specs=[spec for st in stages for spec in st.specs],
            out_specs=[pl.BlockSpec((None, rows, st.width), lambda r, j, m: (j, r, 0)) for st in stages],
            **call,
        )(*(a for st in stages for a in st.args))
        parts = [(o, st.bias) for o, st in zip(outs, stages)]
        at += stages[0].layers
    return [p.sum(0) + bias for p, bias in parts]


def fused_mlp(
    x: jax.Array,
    mlps: tuple[Packed, ...],
    rows: int = 16,
    block: int = CHUNK,
    num_warps: int | None = None,
    num_stages: int | None = None,
    interpret: bool | None = None,
    form: str = "scratch",
) -> tuple[jax.Array, ...]:
    """Every MLP in ``mlps`` (`pack`'s, same input width) on ``x`` [n, in] in one kernel: their outputs
    [n, out_i], in x's dtype. ``rows``: the tile of rows per program (a power of two >= 16); one
    robot's planner has ~530 rows a step, so 16 spreads them over ~34 of the GPU's SMs. ``block``:
    the side of the matmul blocks each layer loops over (a multiple of `CHUNK`; fewer, larger dots per
    program as it grows, more registers and shared memory per dot).
    ``num_warps`` (default rows / 16 within 4..8) and ``num_stages`` (the weight-load pipeline's
    depth; default 3 for 'scratch', 2 for 'resident', whose 256-robot bfloat16 chain took 465 us a step
    at 2 against 667 at 1 in one run and 639 at 3 in another on an H200, session 69): Triton's, per program.
    ``interpret``: Pallas' interpreter instead of Triton (default: off a GPU).
    ``form``: 'scratch', 'resident' or 'split' (`FORMS`; the module docstring)."""
    if form not in FORMS:
        raise ValueError(f"fused_mlp form must be one of {FORMS}, got {form!r}")
    if not is_row_tile(rows):
        raise ValueError(f"fused_mlp rows must be a power of two >= 16, got {rows}")
    if not is_block(block):
        raise ValueError(f"fused_mlp block must be a positive multiple of {CHUNK}, got {block}")
    n, fin = x.shape
    shapes = tuple((m.layers[0][0].shape[0], *(k.shape[1] for k, _ in m.layers)) for m in mlps)
    if any(s[0] != shapes[0][0] for s in shapes) or padded(fin) != shapes[0][0]:
        raise ValueError(f"fused_mlp: input width {fin} does not match the packed layers' {[s[0] for s in shapes]}")
    if n == 0:
        return tuple(jnp.zeros((0, m.out), x.dtype) for m in mlps)
    n_p = -(-n // rows) * rows
    xp = jnp.pad(x, ((0, n_p - n), (0, shapes[0][0] - fin)))
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    kw, barrier = {}, lambda: None  # the interpreter runs a program's ops in order
    if not interpret:
        from jax.experimental.pallas import triton as plt

        warps = num_warps or max(4, min(8, rows // 16))
        stages = num_stages or (2 if form == "resident" else 3)
        kw["compiler_params"] = plt.CompilerParams(num_warps=warps, num_stages=stages)
        barrier = plt.debug_barrier
    if form == "split":
        call = {"interpret": interpret, **kw}
        return tuple(o[:n, : m.out].astype(x.dtype) for o, m in zip(_split_mlps(xp, mlps, rows, block, call), mlps))
    weights = [a for m in mlps for layer in m.layers for a in layer]
    depths = tuple(len(m.layers) for m in mlps)
    # Hidden activations in the weights' dtype: the next layer casts its input to it anyway.
    # ('resident': none, the kernel holds them.)
    hidden = [jax.ShapeDtypeStruct((n_p, k.shape[1]), k.dtype) for m in mlps for k, _ in m.layers[:-1]]
    full = lambda a: pl.BlockSpec(a.shape, lambda i: (0, 0))  # noqa: E731
    tile = lambda a: pl.BlockSpec((rows, a.shape[1]), lambda i: (i, 0))  # noqa: E731
    if form == "resident":
        hidden, kernel = [], functools.partial(_resident_kernel, depths, block)
    else:
        kernel = functools.partial(_kernel, depths, block, barrier)
    outputs = [jax.ShapeDtypeStruct((n_p, s[-1]), x.dtype) for s in shapes]
    outs = pl.pallas_call(
        kernel,
        out_shape=(*outputs, *hidden),
        grid=(n_p // rows,),
        in_specs=[tile(xp), *(full(a) for a in weights)],
        out_specs=tuple(tile(a) for a in (*outputs, *hidden)),
        interpret=interpret,
        **kw,
    )(xp, *weights)
    return tuple(o[:n, : m.out] for o, m in zip(outs, mlps))


def shifted(mlp: Packed, offset: int, width: int) -> Packed:
    """``mlp`` with its output columns moved to ``offset`` .. ``offset + out`` of a ``width``-wide
    output (zeros elsewhere): the cloned policy's actions written straight into the dynamics input's
    action columns, for `rollout`."""
    if offset + mlp.out > width:
        raise ValueError(f"shifted: {mlp.out} outputs at {offset} do not fit {width} columns")
    k, b = mlp.layers[-1]
    k2 = jnp.zeros((k.shape[0], width), k.dtype).at[:, offset : offset + mlp.out].set(k[:, : mlp.out])
    b2 = jnp.zeros((1, width), b.dtype).at[:, offset : offset + mlp.out].set(b[:, : mlp.out])
    return Packed((*mlp.layers[:-1], (k2, b2)), width)


def _rollout_kernel(
    horizon, policy_from, depths, block, bounds, o_ref, f_ref, e_ref, kc_ref, kl_ref, pm_ref, cl_ref, *refs
):
    """One tile of rows through ``horizon`` dreamed steps (`rollout`). Per step: the command slots
    written (o * keep + fill), the action (a policy tile's: clip(pi(o) + noise); a given tile's: its
    given action), the dynamics' residual on o + a (the action in the input's action columns), then
    the last-action slots written (o * keep_la + a @ place + c_la). ``refs``: the dynamics' and the
    policy's (kernel, bias) refs, then the outputs: o per step, a per step, o after the last step."""
    d_depth, p_depth = depths
    dyn, pol = _layer_refs(refs, d_depth, 0), _layer_refs(refs, p_depth, 2 * d_depth)
    traj_ref, act_ref, oh_ref = refs[2 * (d_depth + p_depth) :]
    lo, hi = bounds
    fill, keep = f_ref[...], kc_ref[...]
    is_policy = pl.program_id(0) >= policy_from

    def step(t, o):
        o = o * keep + fill
        traj_ref[t] = o
        e = e_ref[t]
        a = jax.lax.cond(is_policy, lambda: jnp.clip(_resident_mlp(o, pol, block) + e, lo, hi), lambda: e)
        act_ref[t] = a
        o = o + _resident_mlp(o + a, dyn, block)
        exact = jnp.dot(a, pm_ref[...], precision=jax.lax.Precision.HIGHEST, preferred_element_type=jnp.float32)
        return o * kl_ref[...] + exact + cl_ref[...]

    o = jax.lax.fori_loop(0, horizon, step, o_ref[...])
    oh_ref[...] = o * keep + fill


def rollout(
    o0: jax.Array,
    acts: jax.Array,
    n_given: int,
    fill: jax.Array,
    keep: jax.Array,
    keep_la: jax.Array,
    place: jax.Array,
    c_la: jax.Array,
    dyn: Packed,
    pol: Packed,
    bounds: tuple[float, float],
    rows: int = 16,
    block: int = CHUNK,
    num_warps: int | None = None,
    num_stages: int | None = None,
    interpret: bool | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """A whole dreamed horizon of every row in one kernel (the planner's 'horizon' form): each
    program takes a tile of rows through all H steps, its hidden activations and the dreamed state
    held in the program (`_resident_mlp`), so a plan's H dependent model steps are one launch
    instead of two or more per step. Rows are independent within a horizon: nothing but the
    weights is shared between programs.

    Everything is in one ``W``-wide layout, ``W`` the dynamics' padded output width (the observation
    padded, zeros beyond it): ``o0`` [n, W] the rows' start; ``acts`` [H, n, W], the first
    ``n_given`` rows' given actions and the rest's policy noise, each in the dynamics input's action
    columns; ``fill`` [n, W] and ``keep`` [W]: the command slots' writes (o * keep + fill);
    ``keep_la`` [W], ``place`` [W, W] and ``c_la`` [W]: the last-action slots' (o * keep_la + a @ place
    + c_la, exactly, in float32); ``dyn``: the dynamics network (`pack`'s, input and output ``W``
    wide, its output a residual on o); ``pol``: the cloned policy (`shifted` into the action
    columns); ``bounds``: the actions' clip. ``rows``, ``block``, ``num_warps``, ``interpret``: as in
    `fused_mlp`; ``num_stages`` defaults to 2, the resident form's. Returns the rows' o at each step
    after the command write [H, n, W], their actions [H, n, W] and o after the last step [n, W],
    float32."""
    H, n, W = acts.shape
    if dyn.layers[0][0].shape[0] != W or dyn.layers[-1][0].shape[1] != W or pol.layers[0][0].shape[0] != W:
        raise ValueError(f"rollout: the dynamics' input and output and the policy's input must be {W} wide")
    if pol.layers[-1][0].shape[1] != W:
        raise ValueError(f"rollout: the policy's output must be {W} wide (`shifted`)")
    if not is_row_tile(rows):
        raise ValueError(f"rollout rows must be a power of two >= 16, got {rows}")
    if not is_block(block):
        raise ValueError(f"rollout block must be a positive multiple of {CHUNK}, got {block}")
    if not 0 <= n_given <= n:
        raise ValueError(f"rollout: n_given must be in 0..{n}, got {n_given}")
    ceil = lambda k: -(-k // rows) * rows  # noqa: E731
    g_p, p_p = ceil(n_given), ceil(n - n_given)  # given rows, then policy rows, each in whole tiles

    def lay(x, axis):  # rows n -> g_p + p_p along ``axis``: the given rows, then the policy rows, padded
        groups = ((0, n_given, g_p), (n_given, n, p_p))
        parts = [jax.lax.slice_in_dim(x, a, b, axis=axis) for a, b, _ in groups]
        widths = [
            [(0, k - y.shape[axis]) if d == axis else (0, 0) for d in range(x.ndim)]
            for y, (*_, k) in zip(parts, groups)
        ]
        return jnp.concatenate([jnp.pad(y, w) for y, w in zip(parts, widths)], axis)

    def back(x, axis):  # the inverse of ``lay``
        return jnp.concatenate(
            [
                jax.lax.slice_in_dim(x, 0, n_given, axis=axis),
                jax.lax.slice_in_dim(x, g_p, g_p + n - n_given, axis=axis),
            ],
            axis,
        )

    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    kw = {}
    if not interpret:
        from jax.experimental.pallas import triton as plt

        kw["compiler_params"] = plt.CompilerParams(
            num_warps=num_warps or max(4, min(8, rows // 16)), num_stages=num_stages or 2
        )
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    row = lambda x: f32(x).reshape(1, W)  # noqa: E731
    weights = [a for m in (dyn, pol) for layer in m.layers for a in layer]
    full = lambda a: pl.BlockSpec(a.shape, lambda i: (0,) * a.ndim)  # noqa: E731
    tile = pl.BlockSpec((rows, W), lambda i: (i, 0))
    steps = pl.BlockSpec((H, rows, W), lambda i: (0, i, 0))
    small = [row(keep), row(keep_la), f32(place), row(c_la)]
    n_p = g_p + p_p
    traj, a, o_h = pl.pallas_call(
        functools.partial(_rollout_kernel, H, g_p // rows, (len(dyn.layers), len(pol.layers)), block, bounds),
        out_shape=[jax.ShapeDtypeStruct((H, n_p, W), jnp.float32)] * 2 + [jax.ShapeDtypeStruct((n_p, W), jnp.float32)],
        grid=(n_p // rows,),
        in_specs=[tile, tile, steps, *(full(x) for x in small), *(full(x) for x in weights)],
        out_specs=[steps, steps, tile],
        interpret=interpret,
        **kw,
    )(lay(f32(o0), 0), lay(f32(fill), 0), lay(f32(acts), 1), *small, *weights)
    return back(traj, 1), back(a, 1), back(o_h, 0)
