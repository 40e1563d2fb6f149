"""The fused MLP kernel alone against XLA: the planner's per-step networks on its per-step rows.

    python experiments/bench_fused_mlp.py [--rows 544 139264] [--tiles 16 64 128] [--dtypes float32 bfloat16]
                                          [--repeats 50] [--out FILE]

One dreamed step of one robot's planner runs the dynamics + reward networks ([512, 256, 128], input
o_t + a_t = 57) on M + M_pi = 530 rows (544 padded) and the cloned policy (input 45, output 12) on
M_pi = 30; a fleet of 256 robots is 256 x 544 = 139,264 rows. For each row count and dtype this
times XLA (`InternalModel.dynamics_reward` on stacked heads, and `policy`, vmapped over the rows:
what the planner's default ``kernel='xla'`` runs) against `fused_mlp` at each ``--tiles`` rows per
program, and gives the largest difference from XLA's output at the same precision. Random weights
(the cost does not depend on them); every function warmed up twice; medians of ``--repeats`` calls
each ending in ``block_until_ready``. On a CPU the fused kernel runs in Pallas' interpreter: only its
arithmetic means anything there.
"""

from __future__ import annotations

import argparse
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np
from bench_planner import timed

from piploco.config import ModelConfig
from piploco.internal_model import InternalModel

OBS, ACT = 45, 12


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rows", type=int, nargs="+", default=[544, 139264])
    p.add_argument("--tiles", type=int, nargs="+", default=[16, 64, 128])
    p.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"], choices=["float32", "bfloat16"])
    p.add_argument("--repeats", type=int, default=50)
    p.add_argument("--out", default=None)
    args = p.parse_args()
    if any(t < 16 or t & (t - 1) for t in args.tiles) or min(args.rows) < 1:
        p.error("--tiles must be powers of two >= 16 and --rows positive")
    im = InternalModel(ModelConfig(variant="nlm", hidden=(512, 256, 128)), OBS, ACT)
    params = im.init(jax.random.PRNGKey(0))
    dev = jax.devices()[0]
    print(f"device: {dev.device_kind} ({jax.default_backend()}), jax {jax.__version__}", flush=True)
    out = {"device": dev.device_kind, "jax": jax.__version__, "command": " ".join(["python", *sys.argv]), "rows": []}
    for dtype in args.dtypes:
        cast = jax.tree.map(lambda x, d=dtype: x.astype(d), params)
        stacked, packed = jax.jit(im.stack_heads)(cast), jax.jit(im.pack_fused)(cast)  # once per plan call
        xla_dr = jax.jit(lambda p, o, a: jax.vmap(im.dynamics_reward, in_axes=(None, 0, 0))(p, o, a))
        xla_pi = jax.jit(lambda p, o: jax.vmap(im.policy, in_axes=(None, 0))(p, o))
        for n in args.rows:
            k = jax.random.split(jax.random.PRNGKey(n), 2)
            o, a = jax.random.normal(k[0], (n, OBS)), jax.random.normal(k[1], (n, ACT))
            n_pi = max(16, n * 30 // 544)  # the policy rows that go with n dynamics rows
            ref_dr, ref_pi = xla_dr(stacked, o, a), xla_pi(cast, o[:n_pi])
            t_dr = float(np.median(timed(xla_dr, stacked, o, a, repeats=args.repeats)))
            t_pi = float(np.median(timed(xla_pi, cast, o[:n_pi], repeats=args.repeats)))
            row = {"dtype": dtype, "rows": n, "policy_rows": n_pi, "kernel": "xla", "dyn_rew_us": 1e6 * t_dr}
            row["policy_us"] = 1e6 * t_pi
            out["rows"].append(row)
            print(json.dumps(row), flush=True)
            for tile in args.tiles:
                f_dr = jax.jit(lambda p, o, a, t=tile: im.dynamics_reward_rows(p, o, a, rows=t))
                f_pi = jax.jit(lambda p, o, t=tile: im.policy_rows(p, o, rows=t))
                got_dr, got_pi = f_dr(packed, o, a), f_pi(packed, o[:n_pi])
                err = max(
                    float(jnp.max(jnp.abs(got_dr[0] - ref_dr[0]))),
                    float(jnp.max(jnp.abs(got_dr[1] - ref_dr[1]))),
                    float(jnp.max(jnp.abs(got_pi - ref_pi))),
                )
                row = {"dtype": dtype, "rows": n, "policy_rows": n_pi, "kernel": "pallas", "tile": tile}
                row["dyn_rew_us"] = 1e6 * float(np.median(timed(f_dr, packed, o, a, repeats=args.repeats)))
                row["policy_us"] = 1e6 * float(np.median(timed(f_pi, packed, o[:n_pi], repeats=args.repeats)))
                row["max_abs_diff_vs_xla"] = err
                out["rows"].append(row)
                print(json.dumps(row), flush=True)
            if args.out:
                with open(args.out, "w") as f:
                    json.dump(out, f, indent=2)
    print(f"\n{'dtype':>9} {'rows':>7} {'kernel':>7} {'tile':>5} {'dyn+rew us':>11} {'policy us':>10} {'max diff':>9}")
    for r in out["rows"]:
        diff = f"{r['max_abs_diff_vs_xla']:.1e}" if "tile" in r else ""
        print(
            f"{r['dtype']:>9} {r['rows']:>7} {r['kernel']:>7} {r.get('tile', ''):>5} {r['dyn_rew_us']:>11.1f} "
            f"{r['policy_us']:>10.1f} {diff:>9}"
        )


if __name__ == "__main__":
    main()
