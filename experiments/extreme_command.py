"""The paper's extreme-command experiment: target vx = 2, vy = 2 m/s, wz = 0.5 rad/s for 10 s.

    python experiments/extreme_command.py RUN_DIR [--robots 16] [--seconds 10] [--out DIR]
                                          [--samples 500 --iterations 6 --horizon 10]

Runs a trained NLM run's robots in closed loop on flat ground (nominal dynamics, the run's noise)
under three controllers: the constrained MPPI planner (Table I settings; joint limits with a
0.1 rad margin, |roll|, |pitch| <= 0.3 rad, |vx|, |vy| <= 2, |wz| <= 1), the Dreamer's cloned
policy alone, and the PPO expert actor. Writes ``extreme_command.json`` (per controller: achieved
velocities over the last half, optimized commands, roll/pitch extremes, joint-limit violations,
falls) and ``extreme_command.png`` (roll/pitch, commands, and the joint closest to its limit).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from piploco.checkpoint import load_policy
from piploco.config import RandomizationConfig, TerrainConfig
from piploco.deploy import (
    cloned_policy_controller,
    closed_loop,
    deployment_config,
    expert_controller,
    layout_of,
    make_planner,
    planner_controller,
)
from piploco.env import Go1Env
from piploco.go1.constants import JOINT_RANGE
from piploco.planner import PlannerConfig, command_bounds, joint_position_limits, roll_pitch_bounds

TARGET = (2.0, 2.0, 0.5)


def summarize(rec: dict, dt: float) -> dict:
    rec = {k: np.asarray(v) for k, v in rec.items()}
    half = rec["velocity"].shape[0] // 2
    q = rec["q"]
    lo, hi = JOINT_RANGE[:, 0], JOINT_RANGE[:, 1]
    margin = np.minimum(q - lo, hi - q)  # [T, n, 12] distance to the nearest limit
    return {
        "vx_vy_wz_last_half": [
            float(rec["velocity"][half:, :, 0].mean()),
            float(rec["velocity"][half:, :, 1].mean()),
            float(rec["yaw_rate"][half:].mean()),
        ],
        "command_mean": rec["command"].reshape(-1, 3).mean(0).tolist(),
        "max_abs_roll": float(np.abs(rec["roll"]).max()),
        "max_abs_pitch": float(np.abs(rec["pitch"]).max()),
        "rms_roll": float(np.sqrt(np.mean(rec["roll"] ** 2))),
        "rms_pitch": float(np.sqrt(np.mean(rec["pitch"] ** 2))),
        "min_joint_margin_rad": float(margin.min()),
        "steps_within_0.1rad_of_a_limit": float(np.mean(margin.min(-1) < 0.1)),
        "falls": int(rec["fall"].sum()),
        "mean_reward": float(rec["reward"].mean() / dt),
    }


def plot(records: dict, dt: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    for name, rec in records.items():
        t = np.arange(rec["roll"].shape[0]) * dt
        ax[0, 0].plot(t, np.asarray(rec["roll"])[:, 0], label=f"{name} roll")
        ax[0, 0].plot(t, np.asarray(rec["pitch"])[:, 0], "--", label=f"{name} pitch")
        ax[0, 1].plot(t, np.asarray(rec["velocity"])[:, 0, 0], label=f"{name} vx")
        ax[0, 1].plot(t, np.asarray(rec["velocity"])[:, 0, 1], "--", label=f"{name} vy")
        if name == "planner":
            for i, c in enumerate("xyz"):
                ax[1, 0].plot(t, np.asarray(rec["command"])[:, 0, i], label=f"optimized cmd {c}")
        q = np.asarray(rec["q"])[:, 0]
        margin = np.minimum(q - JOINT_RANGE[:, 0], JOINT_RANGE[:, 1] - q)
        j = int(np.argmin(margin.min(0)))
        ax[1, 1].plot(t, q[:, j], label=f"{name} joint {j}")
    for v in TARGET:
        ax[1, 0].axhline(v, color="k", lw=0.5, ls=":")
    for limit in JOINT_RANGE[j]:  # the limits of the last controller's nearest joint
        ax[1, 1].axhline(limit, color="r", lw=0.5)
    ax[0, 0].axhline(0.3, color="r", lw=0.5)
    ax[0, 0].axhline(-0.3, color="r", lw=0.5)
    titles = [
        "roll / pitch (rad), bound 0.3",
        "base velocity (m/s), robot 0",
        "planner's commands",
        "joint nearest a limit",
    ]
    for a, title in zip(ax.flat, titles):
        a.set_title(title)
        a.legend(fontsize=7)
    for a in ax[1]:
        a.set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("--robots", type=int, default=16)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--samples", type=int, default=500)
    ap.add_argument("--policy-samples", type=int, default=30)
    ap.add_argument("--elites", type=int, default=60)
    ap.add_argument("--iterations", type=int, default=6)
    ap.add_argument("--horizon", type=int, default=10)
    ap.add_argument("--out", default=".")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    def deploy(cfg):
        env = dataclasses.replace(
            cfg.env, terrain=TerrainConfig(kind="flat"), randomization=RandomizationConfig(enabled=False)
        )
        return dataclasses.replace(cfg, env=deployment_config(env))

    trainer, policy = load_policy(args.run_dir, deploy)
    env: Go1Env = trainer.env
    layout = layout_of(trainer)
    cons = {
        "joint_limits": joint_position_limits(layout, margin=0.1),
        "roll_pitch": roll_pitch_bounds(layout, 0.3, 0.3),
        "command": command_bounds([-2.0, -2.0, -1.0], [2.0, 2.0, 1.0]),
    }
    pcfg = PlannerConfig(
        horizon=args.horizon,
        iterations=args.iterations,
        num_samples=args.samples,
        num_policy_samples=args.policy_samples,
        num_elites=args.elites,
    )
    planner = make_planner(trainer, pcfg, list(cons.values()))
    im = policy["params"]["im"]
    controllers = {
        "planner": planner_controller(planner, im),
        "cloned_policy": cloned_policy_controller(trainer, im),
        "expert": expert_controller(trainer, policy),
    }
    steps = int(round(args.seconds / env.dt))
    records, result = {}, {"target": TARGET, "robots": args.robots, "seconds": args.seconds}
    result["device"] = jax.devices()[0].device_kind
    result["planner"] = dataclasses.asdict(pcfg)
    for name, ctrl in controllers.items():
        run = jax.jit(lambda key, c=ctrl: closed_loop(env, c, jnp.asarray(TARGET), key, steps, args.robots, cons))
        t0 = time.perf_counter()
        rec = jax.block_until_ready(run(jax.random.PRNGKey(0)))
        wall = time.perf_counter() - t0
        records[name] = {k: v for k, v in rec.items() if k not in ("qpos", "dream", "obs", "next_obs")}
        result[name] = summarize(rec, env.dt) | {"wall_s_incl_compile": wall}
        print(name, json.dumps(result[name]), flush=True)
    (out / "extreme_command.json").write_text(json.dumps(result, indent=2))
    plot(records, env.dt, out / "extreme_command.png")
    print(
        f"\n{'controller':>14} {'vx':>6} {'vy':>6} {'wz':>6} {'max|roll|':>9} {'max|pitch|':>10} "
        f"{'min margin':>10} {'falls':>5}"
    )
    for name in controllers:
        r = result[name]
        v = r["vx_vy_wz_last_half"]
        print(
            f"{name:>14} {v[0]:>6.2f} {v[1]:>6.2f} {v[2]:>6.2f} {r['max_abs_roll']:>9.3f} "
            f"{r['max_abs_pitch']:>10.3f} {r['min_joint_margin_rad']:>10.3f} {r['falls']:>5}"
        )


if __name__ == "__main__":
    main()
