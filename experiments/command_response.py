"""How the cloned policy's tilt answers its command: in the simulator, and in the Dreamer's dreams.

    python experiments/command_response.py RUN_DIR [--target 2 2 0.5] [--scales 1 0.95 0.9 0.85]
        [--robots 16] [--seconds 10] [--seed 1] [--command-ramp 2] [--every 5] [--out DIR] [--tag T]

The planner can only trade a lower command for less tilt where its model sees that trade. For each
scale s, the target's linear axes are scaled by s (wz kept) and:

* **world:** the cloned policy runs in closed loop under that command (extreme_command.py's
  cloned_policy: the same spawns, nominal dynamics, the same command ramp). Reported: the last-half
  velocities, the run's tilt and joint-limit figures (`extreme_command.summarize`), and the *window
  peaks*: the peak abs roll and pitch over the next H policy steps (H: the planner's horizon), averaged
  over last-half states (every ``--every`` steps) and robots.
* **dream:** from the s = 1 run's same states, the noise-free cloned policy dreamed H steps under the
  scaled command (`Planner.policy_rollout`): the same window peaks in the dream, and what the planner's
  objective makes of the command: the model's return sum_k gamma^k r + gamma^H V with the command slots
  holding nu (what the planner scores) and holding the target, and the command governor
  (`Planner.governor`).

A dreamed window-peak drop far below the world's means the model cannot see the command's effect on
the tilt within the horizon. Writes ``<tag>.json``; a bad run directory gives one line and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import extreme_command as xc  # noqa: E402

from piploco.checkpoint import CheckpointError, load_policy  # noqa: E402
from piploco.config import ConfigError  # noqa: E402
from piploco.deploy import cloned_policy_controller, closed_loop, layout_of, make_planner, rate_limited  # noqa: E402
from piploco.env import Go1Env  # noqa: E402
from piploco.planner import PlannerConfig  # noqa: E402


def window_peaks(x: np.ndarray, starts: np.ndarray, horizon: int) -> float:
    """Mean over ``starts`` and robots of max abs x[t+1..t+horizon] (x: [T, n])."""
    return float(np.mean([np.abs(x[t + 1 : t + 1 + horizon]).max(0) for t in starts]))


def window_starts(steps: int, horizon: int, every: int) -> np.ndarray:
    """Last-half states, every ``every`` steps, whose next ``horizon`` steps lie in the run."""
    starts = np.arange(steps // 2, steps - horizon, every)
    if starts.size == 0:
        raise ConfigError(f"--seconds is too short for a {horizon}-step window in the last half")
    return starts


def dreamed(planner, policy, im, obs: jax.Array, nus: jax.Array, target: jax.Array) -> dict:
    """Per command in ``nus`` [S, 3], averaged over ``obs`` [N, obs]: the dream's window peaks of the
    guarded tilt, the model's return with nu and with the target in the command slots, the governor."""
    layout, fns, cfg = layout_of(policy), planner.fns, planner.cfg
    H = cfg.horizon

    def one(o0, nu):
        actions, dream = planner.policy_rollout(im, o0, nu, jnp.zeros((H, planner.action_size)), dream=True)
        states = jnp.concatenate([o0[None], dream[:-1]])  # o_t .. o_{t+H-1}, nu in the command slots
        disc = cfg.gamma ** jnp.arange(H)

        def ret(cmd):
            scored = jax.vmap(layout.set_command, (0, None))(states, cmd)
            r = planner.reward_weight * jax.vmap(fns.reward, in_axes=(None, 0, 0))(im, scored, actions)
            return disc @ r + cfg.gamma**H * fns.value(im, layout.set_command(dream[-1], cmd))

        peaks = planner.guard_peaks(dream)
        return peaks[0], peaks[1], ret(nu), ret(target)

    fn = jax.jit(jax.vmap(jax.vmap(one, (None, 0)), (0, None)))  # [N, S]
    roll, pitch, r_nu, r_tgt = (np.asarray(x).mean(0) for x in fn(obs, nus))
    gov = np.asarray(planner.governor(nus, target))
    return {"roll": roll, "pitch": pitch, "return_nu": r_nu, "return_target": r_tgt, "governor": gov}


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("--target", type=float, nargs=3, default=list(xc.TARGET), metavar=("VX", "VY", "WZ"))
    ap.add_argument("--scales", type=float, nargs="+", default=[1.0, 0.95, 0.9, 0.85])
    ap.add_argument("--robots", type=int, default=16)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=1, help="spawns")
    ap.add_argument("--command-ramp", type=float, default=2.0, help="slew-rate limit per second and axis (0: off)")
    ap.add_argument("--every", type=int, default=5, help="window starts every this many steps")
    ap.add_argument("--horizon", type=int, default=PlannerConfig.horizon)
    ap.add_argument("--tag", default="command_response")
    ap.add_argument("--out", default=".")
    return ap


def run(args) -> dict:
    if not args.scales or args.scales[0] != 1.0 or not all(0 < s <= 1 for s in args.scales):
        raise ConfigError(f"--scales must start at 1 and lie in (0, 1], got {args.scales}")
    if args.robots < 1 or args.every < 1 or not args.command_ramp >= 0:
        raise ConfigError("--robots and --every must be >= 1, --command-ramp >= 0")
    pcfg = PlannerConfig(horizon=args.horizon)
    pcfg.validate()
    policy, weights = load_policy(args.run_dir, xc.deployed("flat"))
    env = Go1Env(policy.config.env)
    steps = int(round(args.seconds / env.dt))
    starts = window_starts(steps, pcfg.horizon, args.every)
    im = weights["params"]["im"]
    planner = make_planner(policy, pcfg)
    ctrl = cloned_policy_controller(policy, im)
    if args.command_ramp > 0:
        ctrl = rate_limited(ctrl, args.command_ramp * env.dt)
    target = np.asarray(args.target, np.float32)
    nus = np.stack([target * np.array([s, s, 1.0], np.float32) for s in args.scales])
    fn = jax.jit(lambda nu, key: closed_loop(env, ctrl, nu, key, steps, args.robots))
    world, first_obs = [], None
    for nu in nus:
        rec = {k: np.asarray(v) for k, v in fn(jnp.asarray(nu), jax.random.PRNGKey(args.seed)).items()}
        if first_obs is None:
            first_obs = rec["obs"][starts].reshape(-1, rec["obs"].shape[-1])
        world.append(
            xc.summarize(rec, env.dt)
            | {
                "window_peak_roll": window_peaks(rec["roll"], starts, pcfg.horizon),
                "window_peak_pitch": window_peaks(rec["pitch"], starts, pcfg.horizon),
            }
        )
    dream = dreamed(planner, policy, im, jnp.asarray(first_obs), jnp.asarray(nus), jnp.asarray(target))
    rows = []
    for i, (s, nu) in enumerate(zip(args.scales, nus)):
        rows.append(
            {
                "scale": s,
                "command": nu.tolist(),
                "world": world[i],
                "dream": {k: float(v[i]) for k, v in dream.items()},
            }
        )
    result = {
        "command_line": " ".join(["python", *sys.argv]),
        "device": jax.devices()[0].device_kind,
        "target": target.tolist(),
        "robots": args.robots,
        "seconds": args.seconds,
        "seed": args.seed,
        "command_ramp_per_s": args.command_ramp,
        "horizon": pcfg.horizon,
        "window_states": int(first_obs.shape[0]),
        "trained_commands": xc.trained_commands(args.run_dir, policy.config),
        "scales": rows,
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{args.tag}.json").write_text(json.dumps(result, indent=2))
    w0, d0 = rows[0]["world"], rows[0]["dream"]
    print(
        f"{'scale':>5} {'vx':>5} {'vy':>5} {'wz':>5} {'max|roll|':>9} {'med robot':>9} {'near lim':>8} "
        f"{'world d-roll':>12} {'dream d-roll':>12} {'world d-pitch':>13} {'dream d-pitch':>13} "
        f"{'R(nu)':>7} {'R(tgt)':>7} {'governor':>8}"
    )
    for r in rows:
        w, d = r["world"], r["dream"]
        v = w["vx_vy_wz_last_half"]
        print(
            f"{r['scale']:>5.2f} {v[0]:>5.2f} {v[1]:>5.2f} {v[2]:>5.2f} {w['max_abs_roll']:>9.3f} "
            f"{w['median_robot_max_abs_roll']:>9.3f} {w['steps_within_0.1rad_of_a_limit']:>8.3f} "
            f"{w['window_peak_roll'] - w0['window_peak_roll']:>12.4f} {d['roll'] - d0['roll']:>12.4f} "
            f"{w['window_peak_pitch'] - w0['window_peak_pitch']:>13.4f} {d['pitch'] - d0['pitch']:>13.4f} "
            f"{d['return_nu']:>7.3f} {d['return_target']:>7.3f} {d['governor']:>8.3f}"
        )
    return result


def main() -> None:
    try:
        run(parser().parse_args())
    except (CheckpointError, ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
