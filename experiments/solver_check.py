"""Does a cheaper Newton solve change the physics? PD stand at the nominal pose, 2 s, per solver setting.

    python experiments/solver_check.py [--iterations 4 2 1] [--robots 4]

Each robot is dropped from its random reset and held by PD at zero action on flat ground with
nominal dynamics; the script prints the final base heights, falls, and the largest base-height
difference from the first setting over the whole rollout.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from piploco.config import EnvConfig, RandomizationConfig, TerrainConfig
from piploco.env import Go1Env


def stand(iterations: int, robots: int, steps: int = 100) -> tuple[np.ndarray, float]:
    cfg = EnvConfig(
        terrain=TerrainConfig(kind="flat"),
        randomization=RandomizationConfig(enabled=False),
        noise_level="none",
        solver_iterations=iterations,
    )
    env = Go1Env(cfg)
    reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
    s = reset(jax.random.split(jax.random.PRNGKey(0), robots))
    heights, falls = [], 0.0
    for _ in range(steps):
        s = step(s, jnp.zeros((robots, env.action_size)))
        heights.append(np.asarray(s.pipeline_state.qpos[:, 2]))
        falls += float(jnp.sum(s.metrics["episode/fall"]))
    return np.asarray(heights), falls


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--iterations", type=int, nargs="+", default=[4, 2, 1])
    p.add_argument("--robots", type=int, default=4)
    args = p.parse_args()
    ref = None
    for it in args.iterations:
        h, falls = stand(it, args.robots)
        ref = h if ref is None else ref
        print(
            f"iterations {it}: final base z {np.round(h[-1], 4).tolist()}, falls {falls:.0f}, "
            f"max |z - z(iterations {args.iterations[0]})| {np.abs(h - ref).max():.4f} m"
        )


if __name__ == "__main__":
    main()
