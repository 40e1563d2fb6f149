"""Which robots piploco's fall test ends before their trunk touches the terrain (HIMLoco ends an episode on
trunk contact only; with feet-only collisions piploco tests base height and tilt instead).

    python experiments/termination_check.py RUN [--robots 64] [--seconds 20] [--max-level 9] [--json FILE]

Rolls the run's deterministic actor out on its training terrain and randomization without auto-reset
(robots spread over levels 0..--max-level, the run's initial command ranges, no command curriculum), and
records for every robot the first step piploco's test ends it and the first step its trunk touches the
terrain as the 'trunk' termination tests it (`piploco.go1.control.trunk_clearance`: the collision box's
surface points against the terrain height under them). A robot ended while the trunk is still clear is
one HIMLoco would have kept. The run's own termination is used for the first (pass a run trained with
'height_tilt').
"""

from __future__ import annotations

import argparse
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np
from run_env import policy_on_training_terrain

from piploco import terrain as terrain_lib
from piploco.env import quat_to_mat
from piploco.go1 import control


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run")
    ap.add_argument("--robots", type=int, default=64)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--max-level", type=int, default=9)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default="")
    args = ap.parse_args()
    if args.robots < 1 or args.seconds <= 0 or args.max_level < 0:
        raise SystemExit("termination_check.py: need --robots >= 1, --seconds > 0 and --max-level >= 0")
    # a bad run stops here in one line, before anything compiles
    policy, weights, env = policy_on_training_terrain(
        "termination_check.py", args.run, args.max_level, auto_reset=False
    )
    act = policy.make_act(**weights)
    n, steps = args.robots, int(round(args.seconds / env.dt))

    def clearance(qpos):
        height = lambda xy: terrain_lib.height_at(env.terrain, xy)  # noqa: E731
        return control.trunk_clearance(qpos[:3], quat_to_mat(qpos[3:7]), height)

    def rollout(key):
        state = jax.vmap(env.reset)(jax.random.split(key, n))

        def step(carry, _):
            state, alive = carry
            nxt = jax.vmap(env.step)(state, act(state.obs, key))
            fell = (nxt.metrics["episode/fall"] > 0) & alive
            rec = {"fell": fell, "clearance": jax.vmap(clearance)(nxt.pipeline_state.qpos), "alive": alive}
            alive = alive & ~fell
            keep = lambda a, b: jnp.where(alive.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)  # noqa: E731
            return (jax.tree.map(keep, nxt, state), alive), rec  # a fallen robot stays where it fell

        _, recs = jax.lax.scan(step, (state, jnp.ones(n, bool)), None, steps)
        return state.task.level, recs

    levels, recs = jax.jit(rollout)(jax.random.PRNGKey(args.seed))
    levels, recs = np.asarray(levels), jax.tree.map(np.asarray, recs)
    touched = (recs["clearance"] < 0) & recs["alive"]
    robots = []
    for i in range(n):
        fell = int(recs["fell"][:, i].argmax()) if recs["fell"][:, i].any() else None
        touch = int(touched[:, i].argmax()) if touched[:, i].any() else None
        clear = None if fell is None else float(recs["clearance"][fell, i])
        robots.append(
            {"level": int(levels[i]), "fell_step": fell, "trunk_touch_step": touch, "clearance_at_fall_m": clear}
        )
    fallen = [r for r in robots if r["fell_step"] is not None]
    early = [r for r in fallen if r["trunk_touch_step"] is None or r["trunk_touch_step"] > r["fell_step"]]
    out = {
        "command": " ".join(["python", *sys.argv]),
        "robots": n,
        "seconds": args.seconds,
        "fell": len(fallen),
        "fell_with_trunk_clear": len(early),
        "trunk_touched_while_alive": int(touched.any(0).sum()),
        "per_robot": robots,
    }
    print(
        f"{n} robots, {args.seconds:g} s: {len(fallen)} fell by piploco's test, "
        f"{len(early)} of them with the trunk clear"
    )
    for r in fallen:
        print(f"  level {r['level']}: fell at step {r['fell_step']}, trunk clearance {r['clearance_at_fall_m']:+.3f} m")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
