"""How an NLM / PLM actor feeds its own previous action back: its actions, its Dreamer inputs, its loop gain.

    python experiments/action_feedback.py RUN [RUN ...] [--robots 64] [--seconds 5] [--seed 0] [--json FILE]

Rolls each run's actor out with its training noise (sampled actions) on its training terrain and
randomization, then reports over robots and steps:
- each robot's largest |action| after the clip (the `action_abs_max` metric training logs);
- each robot's largest |input| the actor takes from the Dreamer's dreamed observations (raw unless the run
  trained with `ppo.normalize_dreams`), against its largest |observation input| (normalized, clipped at 5);
- what the run's observation normalizer holds for the previous action, and its actor's largest output weight;
- on the robots' final states, the gain from the previous action to the action's mean: the largest singular
  value of the 12 x 12 Jacobian d mean / d previous action, through the observation input alone, through the
  dreams alone (the previous action set in the observation the Dreamer dreams from and in the history's
  newest frame) and through both. The observation's previous action is the last action sent, so a gain
  above 1 amplifies a step's action into the next one's.
"""

from __future__ import annotations

import argparse
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np
from run_env import policy_on_training_terrain, sampled_rollout

from piploco.networks import ActorCritic
from piploco.policy import split_obs

SCRIPT = "action_feedback.py"


def quantiles(x) -> dict:
    x = np.asarray(x, np.float64).ravel()
    return {
        "mean": float(x.mean()),
        "median": float(np.median(x)),
        "p99": float(np.percentile(x, 99)),
        "max": float(x.max()),
    }


def feedback(run: str, robots: int, seconds: float, seed: int) -> dict:
    policy, weights, env = policy_on_training_terrain(SCRIPT, run, 9, auto_reset=True)
    cfg = policy.config
    if cfg.model.variant not in ("nlm", "plm"):
        raise SystemExit(
            f"{SCRIPT}: {run} trained model.variant {cfg.model.variant!r}: only NLM and PLM actors see dreams"
        )
    params, ns, npv = weights["params"], weights["norm_state"], weights["norm_priv"]
    act = policy.make_act(**weights, deterministic=False)
    last = env.layout.last_action
    n_dream = cfg.model.horizon * env.layout.size  # the actor input's tail: the dreamed observations
    steps = int(round(seconds / env.dt))

    def record(state, nxt):
        actor_in, _ = policy.inputs(params, ns, npv, state.obs)
        dream, observed = actor_in[:, -n_dream:], actor_in[:, : env.layout.size]
        return nxt.metrics["action_abs_max"], jnp.max(jnp.abs(dream), -1), jnp.max(jnp.abs(observed), -1)

    frame_norm = ns.normalize if cfg.ppo.normalize_dreams else None

    def mean_action(a_obs, a_dream, s, h):
        extra = policy.im.actor_extra(params["im"], s.at[last].set(a_dream), h.at[0, last].set(a_dream), frame_norm)
        x = jnp.concatenate([ns.normalize(s.at[last].set(a_obs)), extra])
        return policy.ac.apply(params["ac"], x[None], method=ActorCritic.policy)[0][0]

    def gains(s, h):
        a = s[last]
        j_obs, j_dream = jax.jacobian(mean_action, (0, 1))(a, a, s, h)
        top = lambda j: jnp.linalg.svd(j, compute_uv=False)[0]  # noqa: E731
        return top(j_obs), top(j_dream), top(j_obs + j_dream)

    rollout = sampled_rollout(env, act, robots, steps, record)
    _, last_state, (action, dream, observed) = jax.jit(rollout)(jax.random.PRNGKey(seed))
    s, h, _, _ = split_obs(last_state.obs)
    g_obs, g_dream, g_both = jax.jit(jax.vmap(gains))(s, h)
    actor = params["ac"]["params"]["actor"]
    out_layer = actor[max(actor, key=lambda k: int(k.split("_")[-1]))]["kernel"]  # Dense_<last>
    return {
        "run": run,
        "normalize_dreams": cfg.ppo.normalize_dreams,
        # what the observation normalizer learned of the previous action, and the actor's output weights
        "previous_action_running_mean_abs_max": float(jnp.max(jnp.abs(ns.mean[last]))),
        "previous_action_running_std_max": float(jnp.max(jnp.sqrt(ns.var[last]))),
        "actor_output_weight_abs_max": float(jnp.max(jnp.abs(out_layer))),
        "action_abs_max": quantiles(action),
        "dream_input_abs_max": quantiles(dream),
        "observation_input_abs_max": quantiles(observed),
        "gain_via_observation": quantiles(g_obs),
        "gain_via_dreams": quantiles(g_dream),
        "gain_both": quantiles(g_both),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", help="run directories (or pretrained)")
    p.add_argument("--robots", type=int, default=64)
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default="")
    args = p.parse_args()
    if args.robots < 1 or args.seconds <= 0:
        raise SystemExit(f"{SCRIPT}: need --robots >= 1 and --seconds > 0")
    rows = []
    for run in args.runs:
        r = feedback(run, args.robots, args.seconds, args.seed)
        rows.append(r)
        print(run + (" (dreams normalized)" if r["normalize_dreams"] else ""))
        mean, std = r["previous_action_running_mean_abs_max"], r["previous_action_running_std_max"]
        print(f"  previous action's running mean up to +-{mean:.2f}, std up to {std:.2f}; ", end="")
        print(f"actor output weights up to {r['actor_output_weight_abs_max']:.3f}")
        for k in [k for k in r if isinstance(r[k], dict)]:
            q = r[k]
            print(
                f"  {k:28s} mean {q['mean']:8.3f}  median {q['median']:8.3f}  p99 {q['p99']:8.3f}  max {q['max']:8.3f}",
                flush=True,
            )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {
                    "command": " ".join(["python", *sys.argv]),
                    "robots": args.robots,
                    "seconds": args.seconds,
                    "seed": args.seed,
                    "rows": rows,
                },
                f,
                indent=2,
            )


if __name__ == "__main__":
    main()
