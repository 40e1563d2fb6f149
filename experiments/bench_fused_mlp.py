"""The fused MLP kernels alone against XLA: the planner's dreamed step, 60 dependent steps in a row.

    python experiments/bench_fused_mlp.py [--robots 1 256] [--tiles 16 32 64] [--blocks 64] [--warps 0]
                                          [--stages 0] [--forms scratch] [--dtypes float32 bfloat16] [--steps 60]
                                          [--repeats 20] [--out FILE]

One dreamed step of one robot's planner runs the cloned policy ([512, 256, 128], o_t -> a_t) on its M_pi = 30
policy rows and then the dynamics + reward networks (o_t + a_t -> o_t+1, r) on all M + M_pi = 530 rows; a plan
at Table I settings is 60 such steps one after the other (N = 6 iterations x H = 10). This times exactly that
chain, ``--steps`` steps in one jitted `lax.scan` (vmapped over ``--robots``), with XLA's kernels
(`InternalModel.policy` and `dynamics_reward` on stacked heads, vmapped over the rows: the planner's default
``kernel='xla'``) against the fused kernels (`policy_rows`, `dynamics_reward_rows`: ``kernel='pallas'``) in
each ``--forms`` form ('scratch', 'resident', 'split': `fused_mlp.FORMS`) at each ``--tiles`` rows per program,
``--blocks`` matmul block side, ``--warps`` warps and ``--stages`` pipeline stages per program (0:
`fused_mlp`'s default; the planner's kernel uses the defaults), and gives the largest
difference of the last step's state from XLA's. Random weights (the cost does not depend on them); warmed up
twice; medians of ``--repeats`` calls, each ending in ``block_until_ready``; ``first_call_s``: the first
call's wall time, compile included. A setting Triton cannot compile
(a block too large for shared memory, say) is recorded with its error's first line and the sweep goes on. On a
CPU the fused kernel runs in Pallas' interpreter: only its arithmetic means anything there.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from bench_planner import timed

from piploco.config import ModelConfig, is_block, is_row_tile
from piploco.fused_mlp import CHUNK, FORMS
from piploco.internal_model import InternalModel

OBS, ACT, M, P = 45, 12, 500, 30


def chain(policy, dyn_rew, steps: int):
    """(params, o [M + P, obs], a [M, A]) -> o after ``steps`` dreamed steps (the planner's step)."""

    def run(params, o, a_given):
        def step(o, _):
            a = jnp.concatenate([a_given, jnp.clip(policy(params, o[M:]), -10.0, 10.0)])
            o_next, r = dyn_rew(params, o, a)
            return 0.5 * o_next + 0.01 * r[:, None], None

        return jax.lax.scan(step, o, None, length=steps)[0]

    return run


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--robots", type=int, nargs="+", default=[1, 256])
    p.add_argument("--tiles", type=int, nargs="+", default=[16, 32, 64])
    p.add_argument("--blocks", type=int, nargs="+", default=[CHUNK], help=f"fused_mlp's block: multiples of {CHUNK}")
    p.add_argument("--warps", type=int, nargs="+", default=[0], help="num_warps per program; 0: the default")
    p.add_argument("--stages", type=int, nargs="+", default=[0], help="num_stages per program; 0: the default")
    p.add_argument("--forms", nargs="+", default=["scratch"], choices=FORMS, help="fused_mlp's kernel forms")
    p.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"], choices=["float32", "bfloat16"])
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--out", default=None)
    args = p.parse_args()
    if not all(map(is_row_tile, args.tiles)) or min(args.robots) < 1 or args.steps < 1:
        p.error("--tiles must be powers of two >= 16, --robots and --steps positive")
    if not all(map(is_block, args.blocks)) or min(args.warps) < 0 or min(args.stages) < 0:
        p.error(f"--blocks must be multiples of {CHUNK}, --warps and --stages >= 0")
    im = InternalModel(ModelConfig(variant="nlm", hidden=(512, 256, 128)), OBS, ACT)
    params = im.init(jax.random.PRNGKey(0))
    dev = jax.devices()[0]
    print(f"device: {dev.device_kind} ({jax.default_backend()}), jax {jax.__version__}", flush=True)
    out = {"device": dev.device_kind, "jax": jax.__version__, "command": " ".join(["python", *sys.argv]), "rows": []}
    xla = chain(jax.vmap(im.policy, in_axes=(None, 0)), jax.vmap(im.dynamics_reward, in_axes=(None, 0, 0)), args.steps)
    for dtype in args.dtypes:
        cast = jax.tree.map(lambda x, d=dtype: x.astype(d), params)
        stacked, packed = jax.jit(im.stack_heads)(cast), jax.jit(im.pack_fused)(cast)  # once per plan call
        for robots in args.robots:
            k = jax.random.split(jax.random.PRNGKey(robots), 2)
            o, a = 0.3 * jax.random.normal(k[0], (robots, M + P, OBS)), jax.random.normal(k[1], (robots, M, ACT))
            f = jax.jit(jax.vmap(xla, in_axes=(None, 0, 0)))
            ref = f(stacked, o, a)
            t = float(np.median(timed(f, stacked, o, a, repeats=args.repeats)))
            rows = [
                {
                    "kernel": "xla",
                    "form": None,
                    "tile": None,
                    "block": None,
                    "warps": None,
                    "stages": None,
                    "median_ms": 1e3 * t,
                    "max_abs_diff_vs_xla": 0.0,
                }
            ]
            grid = itertools.product(args.forms, args.tiles, args.blocks, args.warps, args.stages)
            for form, tile, block, warps, stages in grid:
                kw = {
                    "rows": tile,
                    "block": block,
                    "num_warps": warps or None,
                    "num_stages": stages or None,
                    "form": form,
                }
                fused = chain(
                    lambda p, x, kw=kw: im.policy_rows(p, x, **kw),
                    lambda p, x, y, kw=kw: im.dynamics_reward_rows(p, x, y, **kw),
                    args.steps,
                )
                g = jax.jit(jax.vmap(fused, in_axes=(None, 0, 0)))
                row = {"kernel": "pallas", "form": form, "tile": tile, "block": block, "warps": warps or None}
                row["stages"] = stages or None
                try:
                    start = time.perf_counter()
                    err = float(jnp.max(jnp.abs(g(packed, o, a) - ref)))  # the compile, then one call
                    first = time.perf_counter() - start
                    t = float(np.median(timed(g, packed, o, a, repeats=args.repeats)))
                    rows.append(row | {"median_ms": 1e3 * t, "max_abs_diff_vs_xla": err, "first_call_s": first})
                except Exception as e:  # noqa: BLE001 -- one setting's compile failure ends only its row
                    rows.append(row | {"median_ms": None, "error": str(e).strip().splitlines()[0][:200]})
            for row in rows:
                row = {"dtype": dtype, "robots": robots, **row}
                if row["median_ms"] is not None:
                    row["us_per_step"] = 1e3 * row["median_ms"] / args.steps
                out["rows"].append(row)
                print(json.dumps(row), flush=True)
            if args.out:
                with open(args.out, "w") as fh:
                    json.dump(out, fh, indent=2)
    cols = {"dtype": 9, "robots": 6, "kernel": 7, "form": 8, "tile": 5, "block": 5, "warps": 5, "stages": 6}
    print("\n" + " ".join(f"{k:>{w}}" for k, w in (*cols.items(), ("ms", 9), ("us/step", 9), ("max diff", 9))))
    for r in out["rows"]:
        head = " ".join(f"{r[k] or '':>{w}}" for k, w in cols.items())
        if r["median_ms"] is None:
            print(f"{head}  failed: {r['error'][:60]}")
        else:
            print(f"{head} {r['median_ms']:>9.3f} {r['us_per_step']:>9.1f} {r['max_abs_diff_vs_xla']:>9.1e}")


if __name__ == "__main__":
    main()
