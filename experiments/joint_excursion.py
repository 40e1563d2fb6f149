"""How far do the joints go under random actions, per Newton iterations? Past their URDF ranges (MJX's
joint limits are soft constraints) and past the barrier reward's data bounds (the exponent B d its
exponentials reach, which `env.barrier_relax` can cap).

    python experiments/joint_excursion.py [--std 1 3] [--settings 4 2 1] [--robots 64] [--steps 200] [--out FILE]

Flat ground, training randomization, actions drawn N(0, std^2) per joint at every policy step (the first
policy's std is 1), auto-reset on falls. Prints the largest excursion over robots, steps and joints.
"""

from __future__ import annotations

import argparse
import json
import sys

import jax
import numpy as np

from piploco.config import EnvConfig, TerrainConfig
from piploco.env import Go1Env
from piploco.rewards import barrier_exponent


def excursion(iterations: int, std: float, robots: int, steps: int) -> dict:
    env = Go1Env(EnvConfig(terrain=TerrainConfig(kind="flat"), solver_iterations=iterations))
    lo, hi = env.mj_model.jnt_range[1:, 0], env.mj_model.jnt_range[1:, 1]
    reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
    state = reset(jax.random.split(jax.random.PRNGKey(0), robots))
    key = jax.random.PRNGKey(1)
    past_range, exponent = 0.0, -np.inf
    for _ in range(steps):
        key, k = jax.random.split(key)
        state = step(state, std * jax.random.normal(k, (robots, env.action_size)))
        q = np.asarray(state.pipeline_state.qpos[:, 7:])
        past_range = max(past_range, float(np.max(np.maximum(q - hi, lo - q))))
        exponent = max(exponent, float(np.max(barrier_exponent(q, "data"))))
    return {
        "solver_iterations": iterations,
        "action_std": std,
        "past_urdf_range_rad": past_range,
        "barrier_exponent": exponent,
        "barrier_exp": float(np.exp(exponent)),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--std", type=float, nargs="+", default=[1.0, 3.0])
    p.add_argument("--settings", type=int, nargs="+", default=[4, 2, 1], help="Newton iterations")
    p.add_argument("--robots", type=int, default=64)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--out", default=None)
    args = p.parse_args()
    rows = []
    for std in args.std:
        for k in args.settings:
            r = excursion(k, std, args.robots, args.steps)
            rows.append(r)
            print(
                f"Newton {k}, actions N(0, {std:g}^2): largest joint excursion past its range "
                f"{r['past_urdf_range_rad']:.3f} rad; largest barrier exponent {r['barrier_exponent']:.1f} "
                f"(e^x = {r['barrier_exp']:.3g})",
                flush=True,
            )
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"command": " ".join(["python", *sys.argv]), "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
