"""Does a cheaper constraint solve change the physics? PD stand at the nominal pose, 2 s, per setting.

    python experiments/solver_check.py [--settings 4 2 1 4,nofl 4,nolim] [--robots 4]

A setting is the Newton iteration count, optionally with ``nofl`` (no joint dry friction) and
``nolim`` (no hard joint limits), comma-separated.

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


def stand(setting: str, robots: int, steps: int = 100) -> tuple[np.ndarray, float]:
    iterations, *flags = setting.split(",")
    if not iterations.isdigit() or set(flags) - {"nofl", "nolim"}:
        raise SystemExit(f"error: bad setting {setting!r}: want ITERATIONS[,nofl][,nolim], e.g. 4,nofl")
    cfg = EnvConfig(
        terrain=TerrainConfig(kind="flat"),
        randomization=RandomizationConfig(enabled=False),
        noise_level="none",
        solver_iterations=int(iterations),
        joint_frictionloss="nofl" not in flags,
        joint_limits="nolim" not in flags,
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
    p.add_argument("--settings", nargs="+", default=["4", "2", "1"])
    p.add_argument("--robots", type=int, default=4)
    args = p.parse_args()
    ref = None
    for it in args.settings:
        h, falls = stand(it, args.robots)
        ref = h if ref is None else ref
        print(
            f"setting {it}: final base z {np.round(h[-1], 4).tolist()}, falls {falls:.0f}, "
            f"max |z - z(setting {args.settings[0]})| {np.abs(h - ref).max():.4f} m"
        )


if __name__ == "__main__":
    main()
