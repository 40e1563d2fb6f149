"""The small Cholesky routines (`piploco.small_linalg`) against jax.scipy's, and in the physics.

On the CPU the algorithm runs as XLA ops at the Go1's size (18) and in the Pallas kernels, through
Pallas' interpreter, at small ones (their arithmetic, loads, stores, padding to whole programs and
batching over nested vmaps; 'rows' also at 18); MJX's step under the swap is checked against LAPACK's,
and an env with either kernel form (``cholesky='rows'``, the default, or 'unrolled') lowers for a GPU to
Triton kernels and no cuSOLVER call (only Triton's own compile needs the GPU).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
import pytest
from mujoco import mjx

from piploco import small_linalg as sl
from piploco.config import EnvConfig, TerrainConfig
from piploco.env import Go1Env

from .conftest import NUM, fast_jit


def _spd(key, shape, n):
    g = jax.random.normal(key, (*shape, n, n))
    return g @ jnp.swapaxes(g, -1, -2) / n + 0.1 * jnp.eye(n)


@pytest.mark.parametrize(
    "impl, form, n",
    [("ops", "unrolled", 18), ("interpret", "unrolled", 1), ("interpret", "unrolled", 5)]
    + [("interpret", "rows", n) for n in (1, 5, 18)],
)
def test_factor_and_solve_match_jax_scipy_under_nested_vmaps(impl, form, n):
    """3 x 5 matrices (for the kernels, not a whole program of `PROGRAM`'s: padded; for 'rows' at 5 and
    18 also padded to the tile's power-of-two width) through two vmaps, as robots x seeds; then an
    unbatched right-hand side beside batched factors, and an unbatched factor beside batched right-hand
    sides. One program."""
    ka, kb = jax.random.split(jax.random.PRNGKey(n))
    a, b = _spd(ka, (3, 5), n), jax.random.normal(kb, (3, 5, n))
    factor = lambda a: sl.cho_factor(a, impl=impl, form=form)  # noqa: E731
    solve = lambda c, b: sl.cho_solve(c, b, impl=impl, form=form)  # noqa: E731

    def run(a, b):
        u, x = jax.vmap(jax.vmap(lambda a, b: (factor(a)[0], solve(factor(a), b))))(a, b)
        if impl == "ops":  # plain jnp code: vmap batches it as any other
            return u, x, x[0], x[0]
        x1 = jax.vmap(lambda a: solve(factor(a), b[0, 0]))(a[0])
        x2 = jax.vmap(lambda b: solve((u[0, 0], False), b))(b[0])
        return u, x, x1, x2

    u, x, x1, x2 = fast_jit(run)(a, b)
    ref_u, _ = jsl.cho_factor(a)
    np.testing.assert_allclose(u, ref_u, rtol=0, atol=2e-6 * float(jnp.abs(ref_u).max()))
    assert np.all(np.tril(np.asarray(u), -1) == 0), "the upper factor has zeros below its diagonal, as jax.scipy's"
    np.testing.assert_allclose(np.swapaxes(u, -1, -2) @ u, a, atol=1e-5)
    ref = lambda a, b: jnp.linalg.solve(a, b[..., None])[..., 0]  # noqa: E731
    np.testing.assert_allclose(x, ref(a, b), rtol=1e-4, atol=1e-4)
    if impl != "ops":
        np.testing.assert_allclose(x1, ref(a[0], jnp.broadcast_to(b[0, 0], (5, n))), rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(x2, ref(jnp.broadcast_to(a[0, 0], (5, n, n)), b[0]), rtol=1e-4, atol=1e-4)


def test_what_the_kernels_do_not_take_goes_to_jax_scipy():
    """The fallbacks to jax.scipy: the lower factor, a side past `MAX_N`, a matrix right-hand side, and
    off a GPU the default implementation; and the one-line errors for a bad mode, form or
    implementation."""
    a = _spd(jax.random.PRNGKey(0), (), 6)
    low, lower = sl.cho_factor(a, lower=True, impl="ops")
    assert lower and np.allclose(low @ low.T, a, atol=1e-5)
    big = _spd(jax.random.PRNGKey(1), (), sl.MAX_N + 1)
    u, _ = sl.cho_factor(big, impl="ops")
    np.testing.assert_allclose(u, jsl.cho_factor(big)[0], atol=1e-5)
    rhs = jnp.ones((6, 2))
    got = sl.cho_solve(sl.cho_factor(a, impl="ops"), rhs, impl="ops")
    np.testing.assert_allclose(got, jnp.linalg.solve(a, rhs), atol=1e-4)
    # off a GPU the default is jax.scipy's own, bit for bit
    assert sl.default_impl() == "xla"
    np.testing.assert_array_equal(sl.cho_factor(a, form="rows")[0], jsl.cho_factor(a)[0])
    with pytest.raises(ValueError, match="cholesky must be one of"):
        sl.kernel_form("cusolver")
    assert (
        sl.kernel_form("unrolled") == "unrolled" and sl.kernel_form("rows") == "rows" and sl.kernel_form("xla") is None
    )
    with pytest.raises(ValueError, match="impl must be one of"):
        with sl.patched(impl="cuda"):
            pass
    with pytest.raises(ValueError, match="form must be one of"):
        with sl.patched("xla"):
            pass


def test_the_swap_lasts_only_while_patched_also_after_an_error():
    """No form, or off a GPU without an ``impl`` (LAPACK is faster there), leaves jax.scipy's routines in
    place; a swap ends with its block, also after an error."""
    orig = jsl.cho_factor, jsl.cho_solve
    for form in (None, "rows", "unrolled"):
        with sl.patched(form):
            assert (jsl.cho_factor, jsl.cho_solve) == orig, "the CPU keeps LAPACK's"
    with pytest.raises(RuntimeError):
        with sl.patched(impl="ops"):
            assert jsl.cho_factor is not orig[0] and jsl.cho_solve is not orig[1]
            a = _spd(jax.random.PRNGKey(2), (), 4)
            np.testing.assert_allclose(jsl.cho_factor(a)[0], orig[0](a)[0], atol=1e-6)
            raise RuntimeError("inside")
    assert (jsl.cho_factor, jsl.cho_solve) == orig
    # Nested: no form, or 'xla', puts jax.scipy's own back for its block, and an inner patched keeps the
    # nearest outer impl ('xla' too).
    with sl.patched(impl="ops"):
        with sl.patched(None):
            assert (jsl.cho_factor, jsl.cho_solve) == orig
            with sl.patched("rows"):
                assert jsl.cho_factor is not orig[0], "the outer 'ops' kept"
        with sl.patched("rows", impl="xla"):
            with sl.patched("rows"):
                assert (jsl.cho_factor, jsl.cho_solve) == orig
        assert jsl.cho_factor is not orig[0]
    assert (jsl.cho_factor, jsl.cho_solve) == orig


def test_mjx_steps_on_the_kernels_as_on_xlas_routines(nominal):
    """4 robots dropped onto the ground with random joint velocities, 12 physics steps of MJX with and
    without the swap (the unrolled ops here against LAPACK), in one program: the same states to float32
    rounding, which the contacts amplify a little."""
    env = nominal.env
    data = nominal.fresh(3).pipeline_state  # the fixture's compiled reset (an eager one takes 12 s here)
    qvel = data.qvel.at[:, 6:].add(2.0 * jax.random.normal(jax.random.PRNGKey(4), (NUM, 12)))
    data = data.replace(qvel=qvel, qpos=data.qpos.at[:, 2].add(0.05))

    def steps(d):
        return jax.lax.scan(lambda d, _: (mjx.step(env.mjx_model, d), d.qpos), d, None, length=12)[1]

    def both(d):
        with sl.patched(impl="ops"):
            kernels = jax.vmap(steps)(d)
        return kernels, jax.vmap(steps)(d)

    kernels, xla = fast_jit(both)(data)
    assert np.isfinite(kernels).all()
    assert float(jnp.abs(xla[:, -1] - xla[:, 0]).max()) > 0.01, "the robots moved"
    np.testing.assert_allclose(kernels[:, :2], xla[:, :2], atol=1e-6)
    np.testing.assert_allclose(kernels, xla, atol=1e-4)


@pytest.mark.parametrize("form", sl.FORMS)
def test_an_env_on_the_kernels_lowers_for_a_gpu_to_triton_kernels_and_no_cusolver_call(form):
    """``EnvConfig(cholesky=form)``'s step, with the GPU's kernels (an outer ``patched(impl='triton')``),
    lowered for CUDA: the mass matrix's factor and solve and the Newton solver's are Triton calls of
    that form's kernels, and nothing calls cuSOLVER's potrf (XLA's routines would)."""
    env = Go1Env(EnvConfig(terrain=TerrainConfig(kind="flat"), cholesky=form))
    s = jax.eval_shape(jax.vmap(env.reset), jax.random.split(jax.random.PRNGKey(0), NUM))  # shapes suffice
    with sl.patched(impl="triton"):
        text = jax.jit(jax.vmap(env.step)).trace(s, jnp.zeros((NUM, 12))).lower(lowering_platforms=("cuda",)).as_text()
    assert "potrf" not in text and "cusolver" not in text
    # one factor and one solve kernel, each traced once and called from MJX's three sites of its kind (the
    # mass matrix's, the Newton solver's before and inside its loop): XLA then compiles one Triton kernel
    # of each kind, where a kernel traced per site carried that site's source locations in its IR
    assert text.count("xla.gpu.triton") == 2
    assert (
        text.count(f"call @small_linalg_{form}_factor(") == 3 and text.count(f"call @small_linalg_{form}_solve(") == 3
    )
