"""Batched Cholesky factorization and solve for MJX's small dense matrices: the textbook algorithm,
on a GPU one Pallas (Triton) kernel per call.

MJX factorizes the Go1's 18 x 18 mass matrix once per physics step and the Newton solver's Hessian
once more per step and once per Newton iteration, through ``jax.scipy.linalg.cho_factor`` and
``cho_solve``. On a GPU those lower to cuSOLVER's batched routines, which take about 118 us per call
for 8192 robots' 18 x 18 matrices (one H100, session 49's profile: 68 of the env step's 287 ms of
device time at 8192 robots x 24 steps, 82 ms with the triangular solves). The matrices are tiny:
one robot's factorization is about a thousand multiply-adds. Two forms of kernel (`FORMS`):
- 'rows' (``EnvConfig.cholesky``'s default): a program holds 16 robots' matrices as a [16, 32] tile
  per matrix row (one row entry per lane, 18 of 32 used) and runs the right-looking algorithm, a
  column's scaling and its update of every later column as tile operations, the entries it needs
  picked out by masked sums along the row (within a warp). About n^2 / 2 tile operations: its factor
  kernel compiles in about 10 s. On one H200 at 8192 robots (flat, randomization on) the env step takes
  2.17 ms per physics step against cuSOLVER's 3.09 (+42 % steps/s; mixed terrain +26 %, 32768 robots
  +49 %), NLM training runs 13 % faster and the variant without a model 20 %, for 6-15 s more compile
  per program (session 68).
- 'unrolled': one robot per lane (64 per program), every matrix entry a register, the algorithm as
  straight-line code of ~n^3 / 6 operations. About as fast (on one H100 2.44-2.49 ms per physics step
  against 3.11-3.13, sessions 66 and 67), but each program holding the step compiles 66-105 s longer.
  ptxas at -O0 does not cure it: its factor and solve programs still took over 90 s (one H200, session
  68).
A tile form with one matrix per [32, 32] slice of a program's tile was slower than cuSOLVER's (one
H200, session 66). docs/benchmarks.md, "Session 66" to "Session 68".

`cho_factor` / `cho_solve` have jax.scipy's signatures and results (the upper factor U with zeros
below the diagonal, A = U^T U, for ``lower=False``, the only form MJX uses). The kernels are batched
through `jax.custom_batching.custom_vmap`: however many vmaps wrap the physics (robots, seeds), a
kernel sees one flat batch of matrices. `patched` swaps them in for ``jax.scipy.linalg``'s while
MJX's step is traced (`piploco.env.Go1Env.physics`, ``EnvConfig.cholesky``); the physics is the same
arithmetic in another order, so results agree with cuSOLVER's and LAPACK's to float32 rounding.

Off a GPU `patched` leaves jax.scipy's routines (LAPACK) in place, whatever the form: there they are
faster than the algorithm in XLA ops. That form ('ops', a column's updates as one matrix-vector
product) is what the CPU tests check against jax.scipy and inside MJX's step
(tests/test_small_linalg.py); the kernels' arithmetic, loads, stores and batching are checked in
Pallas' interpreter at small sizes (and the Go1's, for 'rows'), their lowering to Triton at the Go1's,
and their results against cuSOLVER's on a GPU (experiments/bench_cholesky.py). The kernels are not
differentiable (nothing differentiates through the physics here).
"""

from __future__ import annotations

import contextlib
import functools

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jax.experimental import pallas as pl

from piploco.config import CHOLESKY

MAX_N = 32
"""The largest matrix side the kernels take (the 'unrolled' code grows as n^3 / 6; the 'rows' tile is
32 wide)."""

MODES = CHOLESKY
"""``EnvConfig.cholesky``'s values (`piploco.config.CHOLESKY`): see `kernel_form`."""

FORMS = tuple(m for m in MODES if m != "xla")
"""The kernels' forms: 'unrolled' (one matrix per lane, every entry a register: straight-line code of
~n^3 / 6 operations) and 'rows' (one matrix row per lane, a matrix as n row vectors of a [matrices,
32] tile: ~n^2 / 2 tile operations)."""


def kernel_form(mode: str) -> str | None:
    """The kernel form that ``EnvConfig.cholesky`` = ``mode`` swaps in for MJX's step (`FORMS`), or
    None for 'xla' (jax.scipy's own routines)."""
    if mode not in MODES:
        raise ValueError(f"cholesky must be one of {MODES}, got {mode!r}")
    return None if mode == "xla" else mode


def _factor(entry, n):
    """L = U^T, A = L L^T, column by column from A's upper triangle (as jax.scipy's
    ``cho_factor(lower=False)`` reads it): ``entry(i, j)`` gives A[i, j] (one value per matrix of the
    batch); returns {(i, j): L[i, j]} for i >= j."""
    low = {}
    for j in range(n):
        s = entry(j, j)
        for k in range(j):
            s = s - low[j, k] * low[j, k]
        d = jnp.sqrt(s)  # NaN for a matrix that is not positive definite, as cuSOLVER's
        inv = 1.0 / d
        low[j, j] = d
        for i in range(j + 1, n):
            s = entry(j, i)
            for k in range(j):
                s = s - low[i, k] * low[j, k]
            low[i, j] = s * inv
    return low


def _solve(u, b, n):
    """x with U^T U x = b: ``u(i, j)`` gives U[i, j] (i <= j), ``b(i)`` b[i]; returns [x_0 .. x_n-1]."""
    inv = [1.0 / u(i, i) for i in range(n)]
    y = []
    for i in range(n):
        s = b(i)
        for k in range(i):
            s = s - u(k, i) * y[k]
        y.append(s * inv[i])
    x = [None] * n
    for i in reversed(range(n)):
        s = y[i]
        for k in range(i + 1, n):
            s = s - u(i, k) * x[k]
        x[i] = s * inv[i]
    return x


def _factor_kernel(a_ref, u_ref, *, n):
    # a_ref, u_ref: [R, n, n]; every entry an [R] vector, one matrix per lane.
    low = _factor(lambda i, j: a_ref[:, i, j], n)
    zero = jnp.zeros_like(low[0, 0])
    for j in range(n):
        for i in range(n):
            u_ref[:, j, i] = low[i, j] if i >= j else zero


def _solve_kernel(u_ref, b_ref, x_ref, *, n):
    # u_ref [R, n, n], b_ref / x_ref [R, n].
    for i, xi in enumerate(_solve(lambda i, j: u_ref[:, i, j], lambda i: b_ref[:, i], n)):
        x_ref[:, i] = xi


def _width(n: int) -> int:
    """The 'rows' tile's row width: n padded to a power of two (Triton's tensors' sides are)."""
    return 1 << (n - 1).bit_length()


def _rows_io(interpret, n, w, r):
    """The 'rows' kernels' row load and store: ``load(ref, *idx)`` gives the [r, w] rows ``ref[:, *idx,
    :n]`` zero-padded to w, ``store(ref, *idx, v)`` writes v's first n columns there. On a GPU a masked
    Triton load / store of w columns; in the interpreter (which slices refs at their own bounds) a pad
    and a slice."""
    if interpret:
        pad = ((0, 0), (0, w - n))
        load = lambda ref, *i: jnp.pad(ref[(slice(None), *i, slice(None))], pad)  # noqa: E731

        def store(ref, *i_v):
            ref[(slice(None), *i_v[:-1], slice(None))] = i_v[-1][:, :n]

        return load, store
    from jax.experimental.pallas import triton as plt

    mask = jax.lax.broadcasted_iota(jnp.int32, (r, w), 1) < n
    load = lambda ref, *i: plt.load(ref.at[(slice(None), *i, pl.ds(0, w))], mask=mask, other=0.0)  # noqa: E731

    def store(ref, *i_v):
        plt.store(ref.at[(slice(None), *i_v[:-1], pl.ds(0, w))], i_v[-1], mask=mask)

    return load, store


def _pick(x, iota, k):
    """Column k of an [r, w] tile as an [r] vector (a masked sum along the row: Triton has no slicing of
    a value, and the sum stays within a warp)."""
    return jnp.sum(jnp.where(iota == k, x, 0.0), axis=1)


def _factor_rows_kernel(a_ref, u_ref, *, n, interpret):
    # a_ref, u_ref: [R, n, n]; row j of A's upper triangle (A[j, i], i >= j) is column j of A's lower
    # one. Right-looking: column j of L = U's row j is scaled, then taken out of every later column.
    r, w = a_ref.shape[0], _width(n)
    load, store = _rows_io(interpret, n, w, r)
    iota = jax.lax.broadcasted_iota(jnp.int32, (r, w), 1)
    t = [load(a_ref, j) for j in range(n)]
    for j in range(n):
        d = jnp.sqrt(_pick(t[j], iota, j))  # NaN for a matrix that is not positive definite, as cuSOLVER's
        low = jnp.where(iota >= j, t[j] * (1.0 / d)[:, None], 0.0)
        store(u_ref, j, low)
        for k in range(j + 1, n):  # only column k's entries i >= k are read later
            t[k] = t[k] - low * _pick(low, iota, k)[:, None]


def _solve_rows_kernel(u_ref, b_ref, x_ref, *, n, interpret):
    # u_ref [R, n, n] (U's rows, zeros below the diagonal), b_ref / x_ref [R, n]: U^T y = b by rows
    # (right-looking), then U x = y (each x_i one row-times-x sum).
    r, w = u_ref.shape[0], _width(n)
    load, store = _rows_io(interpret, n, w, r)
    iota = jax.lax.broadcasted_iota(jnp.int32, (r, w), 1)
    rows = [load(u_ref, i) for i in range(n)]
    inv = [1.0 / _pick(rows[i], iota, i) for i in range(n)]
    rest, y = load(b_ref), jnp.zeros((r, w), jnp.float32)
    for j in range(n):
        yj = _pick(rest, iota, j) * inv[j]
        y = jnp.where(iota == j, yj[:, None], y)
        rest = rest - rows[j] * yj[:, None]  # U[j, i] y_j out of every later b_i (entry j is not read again)
    x = jnp.zeros((r, w), jnp.float32)
    for i in reversed(range(n)):  # x is zero at and below i, U's row i zero before i
        xi = (_pick(y, iota, i) - jnp.sum(rows[i] * x, axis=1)) * inv[i]
        x = jnp.where(iota == i, xi[:, None], x)
    store(x_ref, x)


KERNELS = {
    "unrolled": {"factor": _factor_kernel, "solve": _solve_kernel},
    "rows": {"factor": _factor_rows_kernel, "solve": _solve_rows_kernel},
}
"""Each form's factor and solve kernels."""

PROGRAM = {"unrolled": (64, 2), "rows": (16, 4)}
"""Each form's matrices per kernel program and warps per program ('unrolled': one matrix per lane;
'rows': a [16, 32] tile over 128 threads, each holding four entries)."""


def _call(kernel, out_shape, *args, interpret, per_program, warps):
    """``kernel`` over a flat batch: every arg [B, ...] is padded to a multiple of ``per_program`` rows
    (with identity matrices / zeros, so padded lanes stay finite) and split into programs of that many."""
    b = args[0].shape[0]
    bp = -(-b // per_program) * per_program
    if bp != b:
        eye = jnp.broadcast_to(jnp.eye(args[0].shape[-1], dtype=args[0].dtype), (bp - b, *args[0].shape[1:]))
        args = (jnp.concatenate([args[0], eye]),) + tuple(
            jnp.concatenate([a, jnp.zeros((bp - b, *a.shape[1:]), a.dtype)]) for a in args[1:]
        )
    spec = lambda a: pl.BlockSpec((per_program, *a.shape[1:]), lambda i: (i,) + (0,) * (a.ndim - 1))  # noqa: E731
    kw = {}
    if not interpret:
        from jax.experimental.pallas import triton as plt

        kw["compiler_params"] = plt.CompilerParams(num_warps=warps, num_stages=1)
    out = jax.ShapeDtypeStruct((bp, *out_shape), args[0].dtype)
    res = pl.pallas_call(
        kernel,
        out_shape=out,
        grid=(bp // per_program,),
        in_specs=[spec(a) for a in args],
        out_specs=spec(out),
        interpret=interpret,
        **kw,
    )(*args)
    return res[:b]


@functools.cache
def _kernel(kind, form, n, interpret, per_program, warps):
    """The factor ('factor': a [B, n, n] -> U) or solve ('solve': U, b [B, n] -> x) kernel of ``form``
    (`FORMS`) as one jitted function, cached: every call site of a program then shares one traced
    kernel, so that its Triton IR (which carries the source locations of its first trace) is the same
    string at every site and XLA compiles it once per program (its kernel cache is keyed by that
    string), where six sites (the mass matrix's and the Newton solver's factor and solve) otherwise made
    six kernels. The env's warm-up barely moved with it (83.6-89.5 s against 89.7-128.4 on an H100,
    sessions 67 and 66): the six compiles were not the cost, each kernel's own compile is."""
    kernel = functools.partial(KERNELS[form][kind], n=n)
    if form == "rows":
        kernel = functools.partial(kernel, interpret=interpret)
    out = (n, n) if kind == "factor" else (n,)
    kw = dict(interpret=interpret, per_program=per_program, warps=warps)

    def fn(*args):
        return _call(kernel, out, *args, **kw)

    fn.__name__ = fn.__qualname__ = f"small_linalg_{form}_{kind}"  # the private function's name in the lowered module
    return jax.jit(fn)


def _flat(x, tail):
    lead = x.shape[: x.ndim - tail]
    return x.reshape((-1, *x.shape[x.ndim - tail :])), lead


def _moved(axis_size, batched, args):
    """custom_vmap's inputs with every one batched along axis 0 (unbatched ones broadcast)."""
    return [a if bt else jnp.broadcast_to(a, (axis_size, *a.shape)) for a, bt in zip(args, batched)]


def _factor_ops(a):
    """The upper factor of one matrix in XLA ops (vmapped like any jnp code): `_factor`'s columns, each
    column's updates as one matrix-vector product, so that it compiles in seconds on a CPU (the fully
    unrolled scalar form, the kernels', took 40 s there)."""
    n = a.shape[-1]
    low = jnp.zeros_like(a)
    for j in range(n):
        s = a[j, j:] - low[j:, :j] @ low[j, :j]
        d = jnp.sqrt(s[0])
        low = low.at[j:, j].set((s / d).at[0].set(d))
    return low.T


def _solve_ops(u, b):
    """`_solve` in XLA ops on one factor and right-hand side, a row's updates as one dot."""
    n = u.shape[-1]
    y = jnp.zeros_like(b)
    for i in range(n):
        y = y.at[i].set((b[i] - u[:i, i] @ y[:i]) / u[i, i])
    x = jnp.zeros_like(b)
    for i in reversed(range(n)):
        x = x.at[i].set((y[i] - u[i, i + 1 :] @ x[i + 1 :]) / u[i, i])
    return x


@functools.cache
def _batched(kind: str, form: str, interpret: bool, per_program: int, warps: int):
    """``form``'s factor ('factor': a -> U) or solve ('solve': U, b -> x) kernel as a function of one
    matrix that every vmap around it turns into one flat batch for the kernel."""
    tails = {"factor": (2,), "solve": (2, 1)}[kind]

    @jax.custom_batching.custom_vmap
    def fn(*args):
        n = args[0].shape[-1]
        flat = [_flat(x, t)[0].astype(jnp.float32) for x, t in zip(args, tails)]
        lead = args[0].shape[: args[0].ndim - 2]
        res = _kernel(kind, form, n, interpret, per_program, warps)(*flat)
        return res.astype(args[-1].dtype).reshape((*lead, *res.shape[1:]))

    @fn.def_vmap
    def _rule(axis_size, in_batched, *args):
        return fn(*_moved(axis_size, in_batched, args)), True

    return fn


IMPLS = ("triton", "interpret", "ops", "xla")
"""How `cho_factor` / `cho_solve` run: 'triton' (the Pallas kernels, compiled for a GPU), 'interpret'
(the same kernels in Pallas' interpreter: slow, for tests of the kernels' loads, stores and batching),
'ops' (the algorithm as plain XLA ops on one matrix, vmapped: the CPU tests' check of it), 'xla'
(jax.scipy's own routines: what `patched` leaves in place)."""


def default_impl() -> str:
    """'triton' on a GPU, 'xla' (jax.scipy's routines: LAPACK on a CPU, faster there) elsewhere."""
    return "triton" if jax.default_backend() == "gpu" else "xla"


def _supported(a: jax.Array) -> bool:
    return a.ndim >= 2 and a.shape[-1] == a.shape[-2] and 1 <= a.shape[-1] <= MAX_N and a.dtype == jnp.float32


_JSL = jsl.cho_factor, jsl.cho_solve
"""jax.scipy's own routines, bound at import: the fallbacks and what `patched`'s 'xla' puts back."""


def _checked_form(form: str) -> str:
    if form not in FORMS:
        raise ValueError(f"small_linalg form must be one of {FORMS}, got {form!r}")
    return form


def cho_factor(a, lower=False, overwrite_a=False, check_finite=True, *, impl=None, form="unrolled", _xla=_JSL[0]):
    """``jax.scipy.linalg.cho_factor`` for float32 matrices up to `MAX_N` on a side, upper factor (MJX's
    use), by the textbook algorithm (``impl``: one of `IMPLS`, default `default_impl`; ``form``: the
    kernels', one of `FORMS`); anything else goes to jax.scipy's own."""
    a, impl, form = jnp.asarray(a), impl or default_impl(), _checked_form(form)
    if lower or not _supported(a) or impl == "xla":
        return _xla(a, lower=lower, overwrite_a=overwrite_a, check_finite=check_finite)
    if impl == "ops":
        return _factor_ops(a), False
    return _batched("factor", form, impl == "interpret", *PROGRAM[form])(a), False


def cho_solve(c_and_lower, b, overwrite_b=False, check_finite=True, *, impl=None, form="unrolled", _xla=_JSL[1]):
    """``jax.scipy.linalg.cho_solve`` for `cho_factor`'s upper factor and one right-hand-side vector
    per matrix, by the textbook algorithm (``impl``, ``form``: as `cho_factor`'s); anything else goes to
    jax.scipy's own."""
    c, lower = c_and_lower
    c, b, impl, form = jnp.asarray(c), jnp.asarray(b), impl or default_impl(), _checked_form(form)
    if lower or not _supported(c) or b.shape != c.shape[:-1] or b.dtype != jnp.float32 or impl == "xla":
        return _xla(c_and_lower, b, overwrite_b=overwrite_b, check_finite=check_finite)
    if impl == "ops":
        return _solve_ops(c, b)
    return _batched("solve", form, impl == "interpret", *PROGRAM[form])(c, b)


_OPEN: list[str] = []
"""The ``impl`` of each `patched` now open, outermost first."""


@contextlib.contextmanager
def patched(form: str | None = "unrolled", impl: str | None = None):
    """While active, ``jax.scipy.linalg.cho_factor`` / ``cho_solve`` are this module's in ``form`` (one
    of `FORMS`; None leaves jax.scipy's in place): wrap the tracing of MJX's step in it (the env passes
    `kernel_form` of its ``EnvConfig.cholesky``). ``impl``: one of `IMPLS` (default `default_impl`); an inner
    `patched` that leaves it None keeps the outer one's, so that ``with patched(impl='triton')`` around
    an env's step (whose physics opens its own) lowers the GPU kernels from any machine. ``form`` None
    or ``impl`` 'xla' put jax.scipy's own in place for the block, also inside an outer `patched`.
    Restores the routines found on entry on exit, also after an error."""
    if impl is not None and impl not in IMPLS:
        raise ValueError(f"small_linalg impl must be one of {IMPLS}, got {impl!r}")
    if form is not None:
        _checked_form(form)
    if impl is None:
        impl = _OPEN[-1] if _OPEN else default_impl()
    orig = jsl.cho_factor, jsl.cho_solve
    if form is None or impl == "xla":  # jax.scipy's own, also inside an outer patched that swapped them
        jsl.cho_factor, jsl.cho_solve = _JSL
    else:
        jsl.cho_factor = functools.partial(cho_factor, impl=impl, form=form)
        jsl.cho_solve = functools.partial(cho_solve, impl=impl, form=form)
    _OPEN.append(impl)  # also where nothing was swapped in: an inner patched keeps it
    try:
        yield
    finally:
        _OPEN.pop()
        jsl.cho_factor, jsl.cho_solve = orig
