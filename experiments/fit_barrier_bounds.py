"""Fit the barrier reward's joint bounds (l, h) from a trained policy's walking data.

The barrier-function paper (Safe-RL-IISc/barrier_shaping) bounds each joint's deviation from the
default pose by ranges taken from a trained policy's data, not by the joint limits. This script
rolls out a run's deterministic actor on the run's own training terrain and randomization, with the
run's initial command ranges, records every joint's deviation q - q_nominal from ``--skip-s`` after
each reset on (the reset draws joints at q_nominal x U(0.5, 1.5), which is not the policy's gait), and
writes the per-joint ``--low-pct`` / ``--high-pct`` percentiles, clipped to the joint ranges (MJX's
soft joint limits let a calf pass its limit by a few hundredths of a radian), as the bounds
(``src/piploco/go1/barrier_bounds.json`` by default, which ``env.barrier_bounds = "data"`` reads).

    python experiments/fit_barrier_bounds.py ../shared/policies/nlm_run --robots 64 --seconds 20
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from piploco.checkpoint import CheckpointError, load_policy
from piploco.config import ConfigError, EvalConfig
from piploco.env import Go1Env
from piploco.evaluate import eval_train_config
from piploco.go1.constants import NOMINAL_Q
from piploco.rewards import BARRIER_BOUNDS

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "src/piploco/go1/barrier_bounds.json"


def walk(env: Go1Env, act, robots: int, steps: int, seed: int):
    """Joint positions [T, n, 12], policy steps since each robot's last reset [T, n], and the falls."""

    @jax.jit
    def run(key):
        k_reset, key = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(k_reset, robots))

        def step(state, _):
            nxt = jax.vmap(env.step)(state, act(state.obs, key))
            out = (nxt.pipeline_state.qpos[:, 7:], nxt.task.step, jnp.sum(nxt.metrics["episode/fall"]))
            return nxt, out

        _, (q, since, falls) = jax.lax.scan(step, state, None, length=steps)
        return q, since, jnp.sum(falls)

    return run(jax.random.PRNGKey(seed))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("--robots", type=int, default=64)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--low-pct", type=float, default=0.5)
    ap.add_argument("--high-pct", type=float, default=99.5)
    ap.add_argument("--skip-s", type=float, default=1.0, help="seconds after each reset left out")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--out", default=str(DEFAULT_OUT))
    args = ap.parse_args()
    if not 0 <= args.low_pct < args.high_pct <= 100:
        raise SystemExit("error: need 0 <= --low-pct < --high-pct <= 100")
    ev = EvalConfig(run_dir=args.run_dir, num_envs=args.robots, seconds=args.seconds, terrain="train")
    try:
        ev.validate()
        policy, weights = load_policy(args.run_dir, lambda c: eval_train_config(c, ev))
    except (CheckpointError, ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    env = Go1Env(policy.config.env)
    steps = int(round(args.seconds / env.dt))
    q, since_reset, falls = jax.device_get(walk(env, policy.make_act(**weights), args.robots, steps, args.seed))
    dq = q[since_reset >= int(round(args.skip_s / env.dt))] - NOMINAL_Q
    if dq.shape[0] < 100:
        raise SystemExit(f"error: only {dq.shape[0]} samples after --skip-s; run longer")
    urdf_low, urdf_high = BARRIER_BOUNDS["urdf"]
    low = np.maximum(np.percentile(dq, args.low_pct, axis=0), urdf_low)
    high = np.minimum(np.percentile(dq, args.high_pct, axis=0), urdf_high)
    out = {
        "low": [round(float(v), 4) for v in low],
        "high": [round(float(v), 4) for v in high],
        "percentiles": [args.low_pct, args.high_pct],
        "samples": int(dq.shape[0]),
        "falls": int(falls),
        "skip_s": args.skip_s,
        "nominal_inside": bool(np.all((low < 0) & (high > 0))),
        "width_vs_urdf": [round(float(v), 3) for v in (high - low) / (urdf_high - urdf_low)],
        "run_dir": args.run_dir,
        "terrain": policy.config.env.terrain.kind,
        "device": jax.devices()[0].device_kind,
        "command": " ".join(["python", *sys.argv]),
    }
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps({k: out[k] for k in ("low", "high", "falls", "nominal_inside", "width_vs_urdf")}))


if __name__ == "__main__":
    main()
