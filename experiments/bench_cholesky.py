"""MJX's small factorizations: `piploco.small_linalg`'s kernels (both forms) against jax.scipy's routines.

    python experiments/bench_cholesky.py [--batches 8192 32768] [--kernels unrolled:64:2 rows:16:4]
                                         [--repeats 20] [--env-envs 8192] [--env-steps 5]
                                         [--sizes 6 12 18] [--size-batch 8192] [--out FILE]

0. **Compile time by size** (``--sizes``, first, so that a short timeout still gets it): for each side
   n, ``--size-batch`` random symmetric positive definite matrices (default 8192): for each form of
   ``--kernels``, the lowering and compile time of the factor's and of the solve's program, their
   agreement with jax.scipy, and their time per call. The 'unrolled' kernels' code grows as n^3 / 6,
   the 'rows' kernels' as n^2 / 2; how their compile time grows with it says where it goes.

1. **Agreement:** the Go1's 18 x 18 matrices as MJX factorizes them (the mass matrix M and the Newton
   solver's Hessian-like M + J^T D J, here M + a random positive semidefinite term of the same scale)
   for ``--batches`` robots: the largest difference of the kernels' factor and solve from jax.scipy's,
   relative to the largest entry.
2. **Time per call:** one jitted vmapped ``cho_factor`` / ``cho_solve`` (and both, as the Newton loop
   calls them) per implementation, medians of ``--repeats`` after two warm-ups, and the compile time of
   the factor's and the solve's program (each printed as it ends); ``--kernels`` FORM:MATRICES:WARPS
   (`small_linalg.FORMS`, and `small_linalg.PROGRAM`'s matrices per program and warps per program:
   'unrolled' takes one matrix per lane, 32 a warp; 'rows' a power of two).
3. **In the physics:** ``--env-envs`` robots of the training env (flat, randomization on) stepped
   ``--env-steps`` policy steps with the same keys and actions under every ``EnvConfig.cholesky``: each
   kernel form's largest joint-position difference from 'xla'.

Off a GPU the kernels run in Pallas' interpreter: this is a GPU script (it runs anywhere, slowly).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
from bench_planner import timed

from piploco import small_linalg as sl
from piploco.config import CHOLESKY, EnvConfig, TerrainConfig
from piploco.env import Go1Env


def go1_matrices(env: Go1Env, batch: int, key) -> tuple[jax.Array, jax.Array]:
    """[batch, 18, 18] matrices like those MJX factorizes (mass matrices of reset poses plus a random
    PSD term of their scale) and right-hand sides."""
    from mujoco import mjx
    from mujoco.mjx._src import support

    s = jax.jit(jax.vmap(env.reset))(jax.random.split(key, batch))
    m = jax.jit(jax.vmap(lambda d: support.full_m(env.mjx_model, mjx.forward(env.mjx_model, d))))(s.pipeline_state)
    k1, k2 = jax.random.split(key)
    j = jax.random.normal(k1, (batch, 40, m.shape[-1])) * jnp.sqrt(jnp.abs(m).max(axis=(1, 2)))[:, None, None] / 8
    h = m + jnp.swapaxes(j, 1, 2) @ j
    return 0.5 * (h + jnp.swapaxes(h, 1, 2)), jax.random.normal(k2, (batch, m.shape[-1]))


XLA_FACTOR = jax.jit(jax.vmap(lambda a: jsl.cho_factor(a)[0]))
XLA_SOLVE = jax.jit(jax.vmap(lambda u, b: jsl.cho_solve((u, False), b)))
"""jax.scipy's routines, vmapped: the references and the 'xla' rows."""


def kernel_fns(impl: str, form: str):
    """``form``'s factor, solve and both in a row (as the Newton loop calls them), vmapped and jitted
    (at `small_linalg.PROGRAM`'s setting now)."""
    f = jax.jit(jax.vmap(lambda a: sl.cho_factor(a, impl=impl, form=form)[0]))
    s = jax.jit(jax.vmap(lambda u, b: sl.cho_solve((u, False), b, impl=impl, form=form)))
    both = jax.jit(jax.vmap(lambda a, b: sl.cho_solve(sl.cho_factor(a, impl=impl, form=form), b, impl=impl, form=form)))
    return f, s, both


def compiled_timed(fn, *args):
    """(``fn`` compiled for ``args``, the seconds its lowering (the kernels traced to Triton IR) and
    compile took: what a program holding it pays before its first call)."""
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    return compiled, time.perf_counter() - t0


def median_us(fn, *args, repeats: int) -> float:
    """`bench_planner.timed`'s median, in microseconds."""
    return 1e6 * float(np.median(timed(fn, *args, repeats=repeats)))


def size_row(n: int, batch: int, impl: str, form: str, repeats: int) -> dict:
    """One ``--sizes`` row: the kernels' compile times, agreement and time per call at side ``n``."""
    k1, k2 = jax.random.split(jax.random.PRNGKey(n))
    j = jax.random.normal(k1, (batch, 2 * n, n))
    a = jnp.swapaxes(j, 1, 2) @ j / (2 * n) + jnp.eye(n)
    b = jax.random.normal(k2, (batch, n))
    u_ref = XLA_FACTOR(a)
    x_ref = XLA_SOLVE(u_ref, b)
    row = {"n": n, "batch": batch, "kernel": ":".join(map(str, (form, *sl.PROGRAM[form])))}
    f, s, _ = kernel_fns(impl, form)
    f, row["factor_compile_s"] = compiled_timed(f, a)
    s, row["solve_compile_s"] = compiled_timed(s, u_ref, b)
    row["factor_rel_diff"] = float(jnp.abs(f(a) - u_ref).max() / jnp.abs(u_ref).max())
    row["solve_rel_diff"] = float(jnp.abs(s(u_ref, b) - x_ref).max() / jnp.abs(x_ref).max())
    row["factor_us"] = median_us(f, a, repeats=repeats)
    row["solve_us"] = median_us(s, u_ref, b, repeats=repeats)
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batches", type=int, nargs="*", default=[8192, 32768], help="none: only --sizes")
    p.add_argument("--kernels", nargs="+", default=["unrolled:64:2", "rows:16:4", "rows:32:4"])
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--env-envs", type=int, default=8192)
    p.add_argument("--env-steps", type=int, default=5)
    p.add_argument("--sizes", type=int, nargs="*", default=[], help="matrix sides for the compile-time rows")
    p.add_argument("--size-batch", type=int, default=8192, help="matrices per --sizes row")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    if any(not 1 <= n <= sl.MAX_N for n in args.sizes) or min(args.batches + [args.size_batch]) < 1:
        sys.exit(f"bench_cholesky.py: --sizes take 1..{sl.MAX_N}, --batches and --size-batch counts >= 1")
    kernels = []
    for spec in args.kernels:
        form, per, warps = (spec.split(":") + ["", ""])[:3]
        ok = form in sl.FORMS and per.isdigit() and warps.isdigit() and int(per) > 0 and int(warps) > 0
        if not ok or int(per) != (32 * int(warps) if form == "unrolled" else 1 << (int(per) - 1).bit_length()):
            sys.exit(
                f"bench_cholesky.py: --kernels takes FORM:MATRICES:WARPS with FORM one of {sl.FORMS}, 32 "
                f"matrices a warp for 'unrolled' (unrolled:64:2), a power of two for 'rows' (rows:16:4): {spec!r}"
            )
        kernels.append((form, int(per), int(warps)))
    dev = jax.devices()[0]
    print(f"device: {dev.device_kind} ({jax.default_backend()}), jax {jax.__version__}", flush=True)
    out = {"device": dev.device_kind, "jax": jax.__version__, "command": " ".join(["python", *sys.argv])}
    out["agreement"], out["timing"], out["sizes"] = [], [], []

    def save():
        if args.out:
            with open(args.out, "w") as f:
                json.dump(out, f, indent=2)

    impl = "triton" if jax.default_backend() == "gpu" else "interpret"
    default = dict(sl.PROGRAM)
    for n in args.sizes:
        for form in dict.fromkeys(k[0] for k in kernels):  # each form once, at its first setting listed
            sl.PROGRAM[form] = next(k[1:] for k in kernels if k[0] == form)
            out["sizes"].append(size_row(n, args.size_batch, impl, form, args.repeats))
            print(json.dumps(out["sizes"][-1]), flush=True)
            save()
    env = Go1Env(EnvConfig(terrain=TerrainConfig(kind="flat")))
    xla_both = jax.jit(jax.vmap(lambda a, b: jsl.cho_solve(jsl.cho_factor(a), b)))
    for batch in args.batches:
        a, b = go1_matrices(env, batch, jax.random.PRNGKey(batch))
        u_ref = XLA_FACTOR(a)
        x_ref = XLA_SOLVE(u_ref, b)
        t = {"batch": batch, "impl": "xla (jax.scipy)"}
        t["factor_us"] = median_us(XLA_FACTOR, a, repeats=args.repeats)
        t["solve_us"] = median_us(XLA_SOLVE, u_ref, b, repeats=args.repeats)
        t["factor_solve_us"] = median_us(xla_both, a, b, repeats=args.repeats)
        out["timing"].append(t)
        print(json.dumps(t), flush=True)
        for form, per, warps in kernels:
            sl.PROGRAM[form] = per, warps
            spec_name = f"{form}:{per}:{warps}"
            f, s, both = kernel_fns(impl, form)
            compile_s, compiled = {}, {}
            for name, fn, fargs in (("factor", f, (a,)), ("solve", s, (u_ref, b))):
                compiled[name], compile_s[name] = compiled_timed(fn, *fargs)  # called below in fn's place
                line = {"batch": batch, "kernel": spec_name, f"{name}_compile_s": compile_s[name]}
                print(json.dumps(line), flush=True)
            f, s = compiled["factor"], compiled["solve"]
            u, x = jax.block_until_ready((f(a), s(u_ref, b)))
            scale_u, scale_x = float(jnp.abs(u_ref).max()), float(jnp.abs(x_ref).max())
            agree = {
                "batch": batch,
                "kernel": spec_name,
                "factor_rel_diff": float(jnp.abs(u - u_ref).max()) / scale_u,
                "solve_rel_diff": float(jnp.abs(x - x_ref).max()) / scale_x,
                "factor_solve_rel_diff": float(jnp.abs(both(a, b) - x_ref).max()) / scale_x,
                "finite": bool(jnp.isfinite(u).all() & jnp.isfinite(x).all()),
            }
            out["agreement"].append(agree)
            t = {"batch": batch, "impl": f"{impl} {spec_name}", "compile_s": sum(compile_s.values())}
            t |= {f"{k}_compile_s": v for k, v in compile_s.items()}
            t["factor_us"] = median_us(f, a, repeats=args.repeats)
            t["solve_us"] = median_us(s, u_ref, b, repeats=args.repeats)
            t["factor_solve_us"] = median_us(both, a, b, repeats=args.repeats)
            out["timing"].append(t)
            print(json.dumps(agree), json.dumps(t), flush=True)
            save()
    sl.PROGRAM.update(default)
    if args.env_envs:
        qpos = {}
        for mode in CHOLESKY:
            e = Go1Env(EnvConfig(terrain=TerrainConfig(kind="flat"), cholesky=mode))
            step = jax.jit(jax.vmap(e.step))
            s = jax.jit(jax.vmap(e.reset))(jax.random.split(jax.random.PRNGKey(0), args.env_envs))
            key, traj = jax.random.PRNGKey(1), []
            for _ in range(args.env_steps):
                key, k = jax.random.split(key)
                s = step(s, jax.random.uniform(k, (args.env_envs, 12), minval=-1.0, maxval=1.0))
                traj.append(s.pipeline_state.qpos)
            qpos[mode] = jnp.stack(traj)
        out["env"] = {"envs": args.env_envs, "policy_steps": args.env_steps}
        for form in sl.FORMS:
            diff = jnp.abs(qpos[form] - qpos["xla"]).max(axis=(1, 2))
            out["env"][form] = {
                "max_qpos_diff_per_step": [float(d) for d in diff],
                "finite": bool(jnp.isfinite(qpos[form]).all()),
            }
        print(json.dumps(out["env"]), flush=True)
    save()
    print(f"\n{'batch':>6} {'impl':>32} {'factor us':>10} {'solve us':>9} {'both us':>8} {'compile s':>10}")
    for t in out["timing"]:
        print(
            f"{t['batch']:>6} {t['impl']:>32} {t['factor_us']:>10.1f} {t['solve_us']:>9.1f} "
            f"{t['factor_solve_us']:>8.1f} {t.get('compile_s', float('nan')):>10.1f}"
        )


if __name__ == "__main__":
    main()
