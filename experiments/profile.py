"""Where the time goes: per-op device time of env.step, a training iteration and a plan (jax.profiler).

    python experiments/profile.py [--targets env train planner] [--envs 8192] [--terrain flat]
        [--train-envs 4096] [--variant nlm] [--steps 24] [--planner-batch 1] [--repeats 3]
        [--cholesky rows] [--out FILE]

* ``env``: ``--steps`` policy steps of every robot (random actions, randomization on), split by the
  env's named scopes: perturb, physics (PD + 4 mjx.step), kinematics, rewards, auto_reset, observe;
* ``train``: one PPO iteration of the paper preset (``--train-envs`` robots, ``--steps`` per env),
  split into act (policy inference in the rollout), env_step, gae, ppo, internal_model (forward and
  backward of each loss) and optimizer;
* ``planner``: one plan per robot of ``--planner-batch`` robots at Table I settings over an NLM
  Dreamer of the paper's sizes, split into dynamics, reward, value, policy, constraints, elites.

``--cholesky`` is ``EnvConfig.cholesky`` for the env and train targets (its default 'rows' and
'unrolled': MJX's small factorizations and solves as `piploco.small_linalg`'s kernels, whose ops show as
Triton calls; 'xla': cuSOLVER's).

Prints each target's top ops (fusions and library calls, with their JAX scope) and the split by scope,
and writes them all to ``--out`` as JSON. See `piploco.profiling` for how the trace is read.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax

from piploco.config import CHOLESKY, EnvConfig, PlannerConfig, RandomizationConfig, TerrainConfig
from piploco.env import Go1Env
from piploco.profiling import format_report, profile

sys.path.insert(0, str(Path(__file__).parent))  # the benchmark scripts beside this one build the targets

ENV_SCOPES = ("physics", "perturb", "kinematics", "rewards", "auto_reset", "observe")
TRAIN_SCOPES = ("env_step", "act", "gae", "internal_model", "ppo", "optimizer")
PLAN_SCOPES = ("dynamics", "reward", "value", "policy", "constraints", "elites")


def env_target(envs: int, terrain: str, steps: int, cholesky: str = EnvConfig.cholesky):
    rand = RandomizationConfig(enabled=True)
    env = Go1Env(EnvConfig(terrain=TerrainConfig(kind=terrain), randomization=rand, cholesky=cholesky))
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), envs))
    vstep = jax.vmap(env.step)

    def run(state, key):
        def body(s, k):
            return vstep(s, jax.random.uniform(k, (envs, env.action_size), minval=-1.0, maxval=1.0)), ()

        return jax.lax.scan(body, state, jax.random.split(key, steps))[0]

    return run, (state, jax.random.PRNGKey(1)), ENV_SCOPES


def train_target(envs: int, steps: int, variant: str, cholesky: str = EnvConfig.cholesky):
    from bench_train import config  # the paper preset at these sizes, as the training benchmark builds it

    from piploco.trainer import Trainer

    trainer = Trainer(config(envs, steps, variant, cholesky=cholesky))
    ts = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    return trainer.iteration, (ts,), TRAIN_SCOPES


def planner_target(batch: int):
    from bench_planner import inputs, make

    planner, params, _ = make(PlannerConfig())
    plan = jax.vmap(planner.plan, in_axes=(None, 0, 0, 0, 0))
    return plan, (params, *inputs(planner, batch)), PLAN_SCOPES


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--targets", nargs="+", default=["env", "train", "planner"], choices=["env", "train", "planner"])
    ap.add_argument("--envs", type=int, default=8192)
    ap.add_argument("--terrain", default="flat", choices=["flat", "mixed"])
    ap.add_argument("--train-envs", type=int, default=4096)
    ap.add_argument("--variant", default="nlm")
    ap.add_argument("--steps", type=int, default=24)
    ap.add_argument("--planner-batch", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--cholesky", default=EnvConfig.cholesky, choices=CHOLESKY, help="EnvConfig.cholesky (env, train)")
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    if min(args.envs, args.train_envs, args.steps, args.planner_batch, args.repeats) < 1:
        raise SystemExit("error: --envs, --train-envs, --steps, --planner-batch and --repeats must be >= 1")
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}")
    builders = {
        "env": lambda: env_target(args.envs, args.terrain, args.steps, args.cholesky),
        "train": lambda: train_target(args.train_envs, args.steps, args.variant, args.cholesky),
        "planner": lambda: planner_target(args.planner_batch),
    }
    out = {"command": " ".join(["python", *sys.argv]), "jax": jax.__version__, "targets": {}}
    for name in args.targets:
        fn, fargs, scopes = builders[name]()
        rep = profile(fn, fargs, args.repeats, scopes, top=args.top)
        rep["settings"] = {
            "env": {"envs": args.envs, "terrain": args.terrain, "steps": args.steps, "cholesky": args.cholesky},
            "train": {"envs": args.train_envs, "steps": args.steps, "variant": args.variant, "cholesky": args.cholesky},
            "planner": {"batch": args.planner_batch},
        }[name]
        out["targets"][name] = rep
        print(format_report(name, rep), flush=True)
        if args.out:  # after every target: a run cut short keeps what it measured
            Path(args.out).write_text(json.dumps(out, indent=2))
        jax.clear_caches()
        del fn, fargs


if __name__ == "__main__":
    main()
