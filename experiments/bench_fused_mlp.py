"""The fused MLP kernels alone against XLA: the planner's dreamed step, 60 dependent steps in a row.

    python experiments/bench_fused_mlp.py [--robots 1 256] [--tiles 16 32 64] [--blocks 64] [--warps 0]
                                          [--stages 0] [--forms scratch] [--dtypes float32 bfloat16] [--steps 60]
                                          [--repeats 20] [--profile] [--out FILE]

One dreamed step of one robot's planner runs the cloned policy ([512, 256, 128], o_t -> a_t) on its M_pi = 30
policy rows and then the dynamics + reward networks (o_t + a_t -> o_t+1, r) on all M + M_pi = 530 rows; a plan
at Table I settings is 60 such steps one after the other (N = 6 iterations x H = 10). This times exactly that
chain, ``--steps`` steps in one jitted `lax.scan` (vmapped over ``--robots``), with XLA's kernels
(`InternalModel.policy` and `dynamics_reward` on stacked heads, vmapped over the rows: the planner's default
``kernel='xla'``) against the fused kernels (`policy_rows`, `dynamics_reward_rows`: ``kernel='pallas'``) in
each ``--forms`` form ('scratch', 'resident', 'split': `fused_mlp.FORMS`; or 'horizon': `horizon_chain`, the
``--steps`` as dreams of H = 10 steps, each one kernel, its difference taken from the same arithmetic on XLA's
kernels) at each ``--tiles`` rows per program, ``--blocks`` matmul block side, ``--warps`` warps and
``--stages`` pipeline stages per program (0: `fused_mlp`'s default; the planner's kernel uses the defaults),
and gives the largest difference of the last step's state from XLA's. Random weights (the cost does not
depend on them); warmed up twice; medians of ``--repeats`` calls, each ending in ``block_until_ready``;
``first_call_s``: the first call's wall time, compile included. A setting Triton cannot compile
(a block too large for shared memory, say) is recorded with its error's first line and the sweep goes on. On a
CPU the fused kernel runs in Pallas' interpreter: only its arithmetic means anything there.

``--profile``: each timed row also gets a `piploco.profiling` trace of its chain (one more compile):
``launches_per_step`` (every op's runs per call, over ``--steps``: on a GPU, kernel launches per dreamed
step), ``op_us_per_step`` (their device time: the rest of ``us_per_step`` is launch gaps and host work)
and its ``top_ops``, each with its share of a step (``us_per_step``, ``runs_per_step``). That is
where a form's time goes: its Pallas kernels (custom calls) against the XLA glue between them.
"""

from __future__ import annotations

import argparse
import functools
import itertools
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from bench_planner import timed

from piploco.config import PLANNER_FORMS, ModelConfig, is_block, is_row_tile
from piploco.deploy import model_fns
from piploco.fused_mlp import CHUNK
from piploco.internal_model import InternalModel
from piploco.profiling import profile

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


H_PLAN = 10
"""Table I's horizon: the 'horizon' form dreams this many steps in one kernel."""


def horizon_chain(rollout, reward, steps: int):
    """The 'horizon' form's chain (``kernel_form='horizon'``): ``steps`` / H dreams of H steps, each one
    kernel (`InternalModel.rollout_rows`: the policy rows' policy and every row's dynamics, step after
    step) and the reward network on all H x (M + P) rows after it; each dream starts where the last
    ended (0.5 o_H + 0.01 sum_t r_t). The same networks on the same rows as ``steps`` steps of
    `chain`."""

    def run(params, o, a_given):
        acts = jnp.concatenate([jnp.broadcast_to(a_given, (H_PLAN, M, ACT)), jnp.zeros((H_PLAN, P, ACT))], 1)

        def dream(o, _):
            traj, a, o_h = rollout(params, o, acts)
            r = reward(params, traj.reshape(-1, OBS), a.reshape(-1, ACT)).reshape(H_PLAN, -1)
            return 0.5 * o_h + 0.01 * r.sum(0)[:, None], None

        return jax.lax.scan(dream, o, None, length=steps // H_PLAN)[0]

    return run


def horizon_reference(policy, dyn_rew, steps: int):
    """`horizon_chain`'s arithmetic on XLA's kernels, step by step: its rows' reference."""

    def run(params, o, a_given):
        def dream(o, _):
            def step(carry, _):
                o, r_sum = carry
                o_next, r = dyn_rew(params, o, jnp.concatenate([a_given, jnp.clip(policy(params, o[M:]), -10.0, 10.0)]))
                return (o_next, r_sum + r), None

            (o_h, r_sum), _ = jax.lax.scan(step, (o, jnp.zeros(M + P)), None, length=H_PLAN)
            return 0.5 * o_h + 0.01 * r_sum[:, None], None

        return jax.lax.scan(dream, o, None, length=steps // H_PLAN)[0]

    return run


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--robots", type=int, nargs="+", default=[1, 256])
    p.add_argument("--tiles", type=int, nargs="+", default=[16, 32, 64])
    p.add_argument("--blocks", type=int, nargs="+", default=[CHUNK], help=f"fused_mlp's block: multiples of {CHUNK}")
    p.add_argument("--warps", type=int, nargs="+", default=[0], help="num_warps per program; 0: the default")
    p.add_argument("--stages", type=int, nargs="+", default=[0], help="num_stages per program; 0: the default")
    p.add_argument("--forms", nargs="+", default=["scratch"], choices=PLANNER_FORMS, help="the planner's kernel forms")
    p.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"], choices=["float32", "bfloat16"])
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--profile", action="store_true", help="trace each timed row: launches and top ops per step")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    if not all(map(is_row_tile, args.tiles)) or min(args.robots) < 1 or args.steps < 1:
        p.error("--tiles must be powers of two >= 16, --robots and --steps positive")
    if not all(map(is_block, args.blocks)) or min(args.warps) < 0 or min(args.stages) < 0:
        p.error(f"--blocks must be multiples of {CHUNK}, --warps and --stages >= 0")
    if "horizon" in args.forms and args.steps % H_PLAN:
        p.error(f"--forms horizon dreams {H_PLAN} steps a kernel: --steps must be a multiple of {H_PLAN}")

    def traced(fn, fargs) -> dict:  # --profile's figures of one row, per dreamed step
        if not args.profile:
            return {}
        try:
            rep, n = profile(fn, fargs, repeats=3, top=8), args.steps
        except Exception as e:  # noqa: BLE001 -- a trace that fails keeps the row's timing
            return {"profile_error": str(e).strip().splitlines()[0][:200]}
        top = [
            {"op": o["op"], "opcode": o["opcode"], "us_per_step": o["us"] / n, "runs_per_step": o["runs"] / n}
            for o in rep["ops"]
        ]
        return {
            "launches_per_step": rep["launches_per_call"] / n,
            "op_us_per_step": rep["op_us_per_call"] / n,
            "profile_source": rep["source"],
            "top_ops": top,
        }

    im = InternalModel(ModelConfig(variant="nlm", hidden=(512, 256, 128)), OBS, ACT)
    params = im.init(jax.random.PRNGKey(0))
    dev = jax.devices()[0]
    print(f"device: {dev.device_kind} ({jax.default_backend()}), jax {jax.__version__}", flush=True)
    out = {"device": dev.device_kind, "jax": jax.__version__, "command": " ".join(["python", *sys.argv]), "rows": []}
    xla_fns = (jax.vmap(im.policy, in_axes=(None, 0)), jax.vmap(im.dynamics_reward, in_axes=(None, 0, 0)))
    xla = chain(*xla_fns, args.steps)
    identity = (jnp.zeros((M + P, OBS)), jnp.ones(OBS), jnp.ones(OBS), jnp.zeros((ACT, OBS)), jnp.zeros(OBS))
    for dtype in args.dtypes:
        cast = jax.tree.map(lambda x, d=dtype: x.astype(d), params)
        stacked, packed = jax.jit(im.stack_heads)(cast), jax.jit(im.pack_fused)(cast)  # once per plan call
        for robots in args.robots:
            k = jax.random.split(jax.random.PRNGKey(robots), 2)
            o, a = 0.3 * jax.random.normal(k[0], (robots, M + P, OBS)), jax.random.normal(k[1], (robots, M, ACT))
            vxla = jax.vmap(xla, in_axes=(None, 0, 0))
            f = jax.jit(vxla)
            ref = f(stacked, o, a)
            ref_h = None  # the 'horizon' rows' reference: the same arithmetic on XLA's kernels
            if "horizon" in args.forms:
                ref_h = jax.jit(jax.vmap(horizon_reference(*xla_fns, args.steps), in_axes=(None, 0, 0)))(stacked, o, a)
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
                | traced(vxla, (stacked, o, a))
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
                fns = model_fns(im, fused=kw)  # the planner's kernels for this setting
                if form == "horizon":  # the dreams' kernels, the reward after them
                    rollout = functools.partial(fns.rollout_rows, n_given=M, slots=identity, bounds=(-10.0, 10.0))
                    fused = horizon_chain(rollout, fns.reward_rows, args.steps)
                else:
                    fused = chain(fns.policy_rows, fns.dynamics_reward_rows, args.steps)
                vfused = jax.vmap(fused, in_axes=(None, 0, 0))
                g = jax.jit(vfused)
                row = {"kernel": "pallas", "form": form, "tile": tile, "block": block, "warps": warps or None}
                row["stages"] = stages or None
                try:
                    start = time.perf_counter()
                    want = ref_h if form == "horizon" else ref
                    err = float(jnp.max(jnp.abs(g(packed, o, a) - want)))  # the compile, then one call
                    first = time.perf_counter() - start
                    t = float(np.median(timed(g, packed, o, a, repeats=args.repeats)))
                    scale = float(jnp.max(jnp.abs(want)))  # undamped dreams grow: the diff's scale
                    row |= {
                        "median_ms": 1e3 * t,
                        "max_abs_diff_vs_xla": err,
                        "xla_max_abs": scale,
                        "first_call_s": first,
                    }
                    rows.append(row | traced(vfused, (packed, o, a)))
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
            line = f"{head} {r['median_ms']:>9.3f} {r['us_per_step']:>9.1f} {r['max_abs_diff_vs_xla']:>9.1e}"
            if "launches_per_step" in r:
                line += f"  {r['launches_per_step']:.1f} runs, {r['op_us_per_step']:.1f} us in ops a step"
            print(line)


if __name__ == "__main__":
    main()
