"""How often HIMLoco's command-curriculum check would pass for a trained policy, against the window rule.

    python experiments/command_curriculum_check.py RUN [--robots 128] [--seconds 40] [--max-level 9]
        [--train-robots 4096] [--draws 20000] [--termination height_tilt|trunk] [--deterministic] [--json FILE]

Rolls the run's actor out with its training noise (sampled actions, as in a rollout) on its training
terrain and randomization, the command curriculum frozen at the run's initial vx range, robots spread over
levels 0..--max-level and moved by the terrain curriculum, and records every finished episode's
curriculum score (the tracking_lin_vel sum over the maximum episode length x its per-step maximum) and
group. Then, at --train-robots robots:

* 'window' (every episode since the last check): the check passes when both groups' mean scores exceed
  0.8, all but deterministic at thousands of episodes per check;
* 'check_step' (HIMLoco: the episodes that end on the check's step): each group ends Poisson(robots x
  share x episodes per robot-step) episodes on that step; --draws Monte Carlo draws of that many of the
  measured scores estimate the chance that both groups' means exceed 0.8, and so the iterations to the
  first widening (a check every episode length of steps).

``--termination`` ends episodes by another rule than the run trained with (HIMLoco's 'trunk' contact
against the default 'height_tilt'): how much of a policy's score the rule itself decides.
``--deterministic`` acts with the actor's mean instead (no training noise), and ``--max-level 0`` keeps
every robot on the easiest row: how much of the score the exploration noise and the terrain take.
"""

from __future__ import annotations

import argparse
import json
import sys

import jax
import numpy as np
from run_env import policy_on_training_terrain, sampled_rollout


def check_step_pass(scores: np.ndarray, episodes_per_step: float, draws: int, rng) -> float:
    """The chance that one HIMLoco check passes for a group: Poisson(``episodes_per_step``) of the group's
    episodes end on the check's step, drawn from ``scores``; it passes when any did and their mean > 0.8."""
    count = rng.poisson(episodes_per_step, draws)
    if len(scores) == 0:
        return 0.0
    means = np.array([rng.choice(scores, k).mean() if k else 0.0 for k in count])
    return float(np.mean((count > 0) & (means > 0.8)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run")
    ap.add_argument("--robots", type=int, default=128)
    ap.add_argument("--seconds", type=float, default=40.0)
    ap.add_argument("--max-level", type=int, default=9)
    ap.add_argument("--train-robots", type=int, default=4096)
    ap.add_argument("--draws", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--termination", default="", help="replace the run's env.termination (default: the run's)")
    ap.add_argument("--deterministic", action="store_true", help="act with the actor's mean (no training noise)")
    ap.add_argument("--json", default="")
    args = ap.parse_args()
    if min(args.robots, args.train_robots, args.draws) < 1 or args.seconds <= 0 or args.max_level < 0:
        raise SystemExit(
            "command_curriculum_check.py: need --robots, --train-robots, --draws >= 1, --seconds > 0, --max-level >= 0"
        )
    # a bad run stops here in one line, before anything compiles
    policy, weights, env = policy_on_training_terrain(
        "command_curriculum_check.py", args.run, args.max_level, auto_reset=True, termination=args.termination
    )
    train = policy.config
    cfg = train.env
    act = policy.make_act(**weights, deterministic=args.deterministic)
    n, steps = args.robots, int(round(args.seconds / env.dt))

    def record(state, nxt):
        ended = nxt.task.curriculum[:, :2] - state.task.curriculum[:, :2]  # (score x done, done)
        return ended, nxt.metrics["episode/fall"], nxt.metrics["terrain_level"]

    first, _, (ended, fell, level) = jax.jit(sampled_rollout(env, act, n, steps, record))(jax.random.PRNGKey(args.seed))
    high = first.task.high_vel
    high, ended, fell, level = (np.asarray(x) for x in (high, ended, fell, level))
    done = ended[..., 1] > 0
    scores, falls = ended[..., 0][done], fell[done] > 0
    group = np.broadcast_to(high, done.shape)[done]
    rng = np.random.default_rng(args.seed)
    share = float(cfg.commands.high_vel_share)
    groups, p_pass = {}, []
    for name, g, frac in (("low", ~group, 1 - share), ("high", group, share)):
        s = scores[g]
        robots = int(np.sum(high if name == "high" else ~high))
        rate = len(s) / max(robots * steps, 1)  # episodes ended per robot-step
        lam = args.train_robots * frac * rate  # episodes ending on one check's step
        p = check_step_pass(s, lam, args.draws, rng)
        p_pass.append(p)
        groups[name] = {
            "robots": robots,
            "episodes": len(s),
            "falls": int(np.sum(falls[g])),
            "score_mean": float(np.mean(s)) if len(s) else None,
            "score_sd": float(np.std(s)) if len(s) else None,
            "share_above_0.8": float(np.mean(s > 0.8)) if len(s) else None,
            "episodes_per_check_step": lam,
            "check_step_pass": p,
        }
    both = p_pass[0] * p_pass[1]  # the groups' samples are independent
    window = all(groups[k]["score_mean"] is not None and groups[k]["score_mean"] > 0.8 for k in groups)
    per_check = train.env.episode_steps / train.ppo.num_steps  # iterations between checks
    out = {
        "command": " ".join(["python", *sys.argv]),
        "robots": n,
        "seconds": args.seconds,
        "termination": env.config.termination,
        "deterministic": args.deterministic,
        "max_level": args.max_level,
        "mean_terrain_level": float(level.mean()),
        "vx_range": list(cfg.commands.vx_range),
        "groups": groups,
        "window_passes": window,
        "check_step_pass_both": both,
        "iterations_per_check": per_check,
        "iterations_to_first_widening": per_check / both if both > 0 else None,
    }
    print(f"{n} robots, {args.seconds:g} s, mean level {out['mean_terrain_level']:.2f}:")
    for name, g in groups.items():
        if not g["episodes"]:
            print(f"  {name}: no finished episode (a longer rollout or more robots)")
            continue
        print(
            f"  {name}: {g['episodes']} episodes ({g['falls']} falls), score {g['score_mean']:.3f} +- "
            f"{g['score_sd']:.3f}, {100 * g['share_above_0.8']:.0f} % above 0.8; at {args.train_robots} robots "
            f"{g['episodes_per_check_step']:.2f} end on a check's step, which passes {100 * g['check_step_pass']:.1f} %"
        )
    first = out["iterations_to_first_widening"]
    print(
        f"window rule: {'passes' if window else 'fails'}; check-step rule: both pass {100 * both:.2f} % of checks "
        f"(one per {per_check:g} iterations): first widening after ~{first:.0f} iterations"
        if first
        else f"window rule: {'passes' if window else 'fails'}; check-step rule: never passes"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
