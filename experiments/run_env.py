"""The experiments' shared loader: a run's policy and its training env with the command curriculum frozen."""

from __future__ import annotations

import dataclasses

import jax

from piploco.checkpoint import CheckpointError, load_policy
from piploco.config import ConfigError
from piploco.env import Go1Env


def policy_on_training_terrain(script: str, run: str, max_level: int, auto_reset: bool, termination: str = ""):
    """(policy, weights, env): the run's actor and its training terrain and randomization, robots spread over
    levels 0..``max_level``, the run's initial command ranges (no command curriculum); ``termination``, if
    given, replaces the run's (`EnvConfig.termination`). A bad run or config stops in one line naming
    ``script``, before anything compiles."""
    try:
        policy, weights = load_policy(run)
        cfg = policy.config.env
        env_cfg = dataclasses.replace(
            cfg,
            auto_reset=auto_reset,
            terrain=dataclasses.replace(cfg.terrain, max_init_level=min(max_level, cfg.terrain.num_rows - 1)),
            commands=dataclasses.replace(cfg.commands, curriculum=False),
            termination=termination or cfg.termination,
        )
        env_cfg.validate()
    except (CheckpointError, ConfigError) as e:
        raise SystemExit(f"{script}: {e}") from None
    return policy, weights, Go1Env(env_cfg)


def sampled_rollout(env: Go1Env, act, robots: int, steps: int, record):
    """A jit-able ``rollout(key) -> (first state, last state, records)``: ``robots`` fresh robots stepped
    ``steps`` times by ``act(obs, key)``, ``record(state, next_state)`` kept at every step (stacked first)."""

    def rollout(key):
        k_reset, key = jax.random.split(key)
        first = jax.vmap(env.reset)(jax.random.split(k_reset, robots))

        def step(carry, _):
            state, key = carry
            key, k_act = jax.random.split(key)
            nxt = jax.vmap(env.step)(state, act(state.obs, k_act))
            return (nxt, key), record(state, nxt)

        (last, _), records = jax.lax.scan(step, (first, key), None, steps)
        return first, last, records

    return rollout
