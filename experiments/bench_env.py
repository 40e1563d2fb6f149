"""Env throughput: policy steps per second and peak device memory of the jitted, vmapped Go1 env.

    python experiments/bench_env.py [--envs 1024 4096 8192 32768] [--terrain flat mixed]
                                    [--randomization on off] [--steps 20] [--repeats 5] [--out FILE]
                                    [--solver-iterations 4] [--ls-iterations 5] [--physics-only]
                                    [--no-frictionloss] [--no-joint-limits] [--collision feet full]
                                    [--cholesky xla unrolled rows]

Random actions in U(-1, 1); each timed call is one jitted ``lax.scan`` of ``--steps`` policy steps
(4 physics substeps each) of every robot. Warm-up runs twice before timing; medians are reported.
``--collision feet full`` also times the full-collision model (trunk, hips, thighs and calves against
the ground and the heightfield; legs then cannot pass through stair risers) against the feet-only one.
``--cholesky xla unrolled rows`` times MJX's small factorizations by jax.scipy's routines (cuSOLVER on a
GPU) against `piploco.small_linalg`'s two kernel forms ('rows', ``EnvConfig.cholesky``'s default), in
one run.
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

from piploco.config import CHOLESKY, EnvConfig, RandomizationConfig, TerrainConfig
from piploco.env import Go1Env


def bench(
    num_envs: int,
    terrain: str,
    randomization: bool,
    steps: int,
    repeats: int,
    solver_iterations: int = 4,
    ls_iterations: int = 5,
    physics_only: bool = False,
    frictionloss: bool = True,
    joint_limits: bool = True,
    collision: str = "feet",
    cholesky: str = EnvConfig.cholesky,
) -> dict:
    cfg = EnvConfig(
        terrain=TerrainConfig(kind=terrain),
        randomization=RandomizationConfig(enabled=randomization),
        solver_iterations=solver_iterations,
        ls_iterations=ls_iterations,
        joint_frictionloss=frictionloss,
        joint_limits=joint_limits,
        collision=collision,
        cholesky=cholesky,
    )
    env = Go1Env(cfg)
    reset = jax.jit(jax.vmap(env.reset))
    if physics_only:  # PD + 4 mjx.step only: no observations, rewards, terrain scan or resets

        def one(state, a):
            data, _ = env.physics(state.pipeline_state, a, state.task)
            return state.replace(pipeline_state=data)

        vstep = jax.vmap(one)
    else:
        vstep = jax.vmap(env.step)

    @jax.jit
    def run(state, key):
        def body(s, k):
            a = jax.random.uniform(k, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
            return vstep(s, a), ()

        state, _ = jax.lax.scan(body, state, jax.random.split(key, steps))
        return state

    state = reset(jax.random.split(jax.random.PRNGKey(0), num_envs))
    key = jax.random.PRNGKey(1)
    t0 = time.perf_counter()
    for _ in range(2):
        key, k = jax.random.split(key)
        state = jax.block_until_ready(run(state, k))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        key, k = jax.random.split(key)
        t0 = time.perf_counter()
        state = jax.block_until_ready(run(state, k))
        times.append(time.perf_counter() - t0)
    med = float(np.median(times))
    stats = jax.devices()[0].memory_stats() or {}
    return {
        "num_envs": num_envs,
        "terrain": terrain,
        "solver_iterations": solver_iterations,
        "ls_iterations": ls_iterations,
        "physics_only": physics_only,
        "joint_frictionloss": frictionloss,
        "joint_limits": joint_limits,
        "collision": collision,
        "cholesky": cholesky,
        "constraint_rows": int(env._data0._impl.efc_J.shape[0]) if hasattr(env._data0, "_impl") else None,
        "randomization": randomization,
        "steps_per_s": num_envs * steps / med,
        "median_call_s": med,
        "ms_per_physics_step": 1e3 * med / (steps * cfg.substeps),
        "warmup_s": compile_s,
        "peak_mem_gib": stats.get("peak_bytes_in_use", 0) / 2**30,
        "nan_resets": float(jnp.sum(state.metrics["nan_resets"])),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--envs", type=int, nargs="+", default=[1024, 4096, 8192, 32768])
    p.add_argument("--terrain", nargs="+", default=["flat", "mixed"], choices=["flat", "mixed"])
    p.add_argument("--randomization", nargs="+", default=["on", "off"], choices=["on", "off"])
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--solver-iterations", type=int, default=4)
    p.add_argument("--ls-iterations", type=int, default=5, help="line-search iterations per Newton iteration")
    p.add_argument("--physics-only", action="store_true", help="time PD + mjx.step alone (where the time goes)")
    p.add_argument("--no-frictionloss", action="store_true", help="drop the joints' dry friction rows")
    p.add_argument("--no-joint-limits", action="store_true", help="drop the joints' hard limit rows")
    p.add_argument("--collision", nargs="+", default=["feet"], choices=["feet", "full"])
    p.add_argument("--cholesky", nargs="+", default=[EnvConfig.cholesky], choices=CHOLESKY)
    p.add_argument("--out", default=None)
    args = p.parse_args()
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}")
    rows = []
    grid = itertools.product(args.collision, args.terrain, args.randomization, args.envs, args.cholesky)
    for collision, terrain, rand, n, cholesky in grid:
        r = bench(
            n, terrain, rand == "on", args.steps, args.repeats, args.solver_iterations, args.ls_iterations,
            args.physics_only, not args.no_frictionloss, not args.no_joint_limits, collision, cholesky,
        )  # fmt: skip
        rows.append(r)
        print(json.dumps(r), flush=True)
        save(args.out, rows)  # after every row: a run cut short keeps what it measured
    mode = "physics only" if args.physics_only else "full env step"
    print(
        f"\n{mode}, solver iterations {args.solver_iterations} (line search {args.ls_iterations}), "
        f"frictionloss {not args.no_frictionloss}, "
        f"joint limits {not args.no_joint_limits}"
    )
    print(
        f"{'collision':>9} {'cholesky':>9} {'envs':>7} {'terrain':>7} {'rand':>5} {'steps/s':>12} "
        f"{'ms/physics step':>16} {'peak GiB':>9} {'warmup s':>9}"
    )
    for r in rows:
        print(
            f"{r['collision']:>9} {r['cholesky']:>9} {r['num_envs']:>7} {r['terrain']:>7} {str(r['randomization']):>5} "
            f"{r['steps_per_s']:>12,.0f} {r['ms_per_physics_step']:>16.3f} {r['peak_mem_gib']:>9.2f} "
            f"{r['warmup_s']:>9.1f}"
        )


def save(path, rows) -> None:
    if path:
        with open(path, "w") as f:
            device, command = jax.devices()[0].device_kind, " ".join(["python", *sys.argv])
            json.dump({"device": device, "jax": jax.__version__, "command": command, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
