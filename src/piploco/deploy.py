"""Sim deployment: drive the MJX Go1 with the planner (or a policy) in closed loop and record it all.

``closed_loop(env, controller, target, key, steps, num_envs)`` holds every robot's command at
``target``, runs ``controller`` on its observations and records, per step: the observation, the
action, the command the controller chose, its dream (the planner's predicted trajectory), the
value of every named deployment constraint on the *real* next observation, roll and pitch, joint
positions, falls, and ``qpos`` for a video. One jitted ``lax.scan``; ``num_envs`` robots at once.

Controllers share one signature, ``act(carry, obs_dict, target [n, 3], key) -> (action, command,
carry, extras)``, ``extras`` a dict with at least ``dream`` [n, H+1, obs]; the planner's also holds
its per-call diagnostics (feasible samples, share of cloned-policy elites, ||a - pi(o; nu)||, whether
the plan or the policy fallback acted), recorded as ``plan/<name>``:

* `planner_controller`: constrained MPPI over the NLM Dreamer (the same functions training uses);
* `cloned_policy_controller`: the Dreamer's cloned policy pi_theta alone (the planner's warm start);
* `expert_controller`: the trained PPO actor;
* `rate_limited(controller, rate)`: any of them given the target through a slew-rate limit.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping
from typing import NamedTuple

import jax
import jax.numpy as jnp

from piploco.config import EnvConfig
from piploco.env import Go1Env
from piploco.go1.obs import ObsLayout, roll_pitch
from piploco.planner import Constraint, ModelFns, Planner, PlannerConfig, joint_limit_distance, tilt
from piploco.policy import Policy


class Controller(NamedTuple):
    init: Callable[[int], object]
    act: Callable


def deployment_config(env: EnvConfig) -> EnvConfig:
    """The env config with commands held by the caller: no resampling, no heading mode, no curriculum."""
    commands = dataclasses.replace(
        env.commands, heading_command=False, resample_time=1e6, curriculum=False, zero_below=0.0
    )
    return dataclasses.replace(env, commands=commands, auto_reset=True)


def layout_of(policy: Policy) -> ObsLayout:
    return ObsLayout(policy.config.env.use_ang_vel)


def dreamer_fns(policy: Policy, stacked_heads: bool = True, fused: dict | None = None) -> ModelFns:
    """The NLM Dreamer's (dynamics, reward, value, cloned policy), the very functions trained.

    ``stacked_heads``: the search runs dynamics and reward as one stacked network
    (`InternalModel.stack_heads`), fewer launches for one robot; False runs them one after the other,
    faster for fleets (one H200, 4096 robots: 3,103 against 2,551 plans/s; docs/benchmarks.md). Same plans.
    ``fused``: also the row-batched fused kernels (`InternalModel.pack_fused`) that
    ``PlannerConfig.kernel='pallas'`` runs, with these `fused_mlp` settings (`PlannerConfig.fused_kernel`:
    rows, block, form).
    """
    return model_fns(policy.im, stacked_heads, fused)


def model_fns(im, stacked_heads: bool = True, fused: dict | None = None) -> ModelFns:
    """`dreamer_fns` of an `InternalModel` (a run's, or a random one's for benchmarks)."""
    if im.cfg.variant != "nlm":
        raise ValueError(f"the planner plans over the NLM Dreamer; this run trained {im.cfg.variant!r}")
    fns = ModelFns(im.dynamics, im.reward, im.value, im.policy)
    if fused is not None:
        # 'horizon': the dreams in one kernel each (`rollout_rows`), every other network call resident.
        horizon = fused["form"] == "horizon"
        rows = fused | {"form": "resident"} if horizon else fused
        rollout = {k: v for k, v in fused.items() if k != "form"}
        return fns._replace(
            prepare=im.pack_fused,
            policy_rows=functools.partial(im.policy_rows, **rows),
            dynamics_reward_rows=functools.partial(im.dynamics_reward_rows, **rows),
            reward_rows=functools.partial(im.reward_rows, **rows),
            rollout_rows=functools.partial(im.rollout_rows, **rollout) if horizon else None,
        )
    return fns._replace(prepare=im.stack_heads, dynamics_reward=im.dynamics_reward) if stacked_heads else fns


def tracking_scales(policy: Policy) -> tuple[float, float]:
    """The run's per-step tracking-reward weights (scale * dt), the units of the model's reward."""
    r, dt = policy.config.env.rewards, policy.config.env.dt
    return (r.tracking_lin_vel * dt, r.tracking_ang_vel * dt)


def make_planner(
    policy: Policy, config: PlannerConfig | None = None, constraints=(), stacked_heads: bool = True, **kw
) -> Planner:
    """The planner over a run's NLM Dreamer, with the run's observation layout and tracking scales
    (``stacked_heads``: `dreamer_fns`'; False for a fleet on XLA's kernels, unused on the fused ones).
    For a fleet on a GPU, ``config=PlannerConfig.fleet()`` is the fastest setting measured."""
    layout = layout_of(policy)
    kw = {"set_command": layout.set_command, "set_last_action": layout.set_last_action} | kw
    kw.setdefault("tracking_scales", tracking_scales(policy))
    kw.setdefault("obs_size", policy.obs_size)
    kw.setdefault("guard", tilt(layout))
    kw.setdefault("limit_distance", joint_limit_distance(layout))
    fused = None if config is None else config.fused_kernel
    return Planner(dreamer_fns(policy, stacked_heads, fused), policy.action_size, config, constraints=constraints, **kw)


def planner_controller(planner: Planner, params_im) -> Controller:
    plan = jax.vmap(planner.plan, in_axes=(None, 0, 0, 0, 0))

    def init(n):
        return jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), planner.init_state())

    def act(carry, obs, target, key):
        keys = jax.random.split(key, target.shape[0])
        action, command, carry, info = plan(params_im, carry, obs["state"], target, keys)
        keep = (
            "dream",
            "n_feasible",
            "elite_policy_share",
            "policy_gap",
            "used_plan",
            "advantage",
            "violation",
            "model_error",
            "n_searched",
            "departed",
            "tilted",
        )
        return action, command, carry, {k: info[k] for k in keep}

    return Controller(init, act)


def cloned_policy_controller(policy: Policy, params_im) -> Controller:
    layout, fns = layout_of(policy), dreamer_fns(policy)

    def act(carry, obs, target, key):
        o = jax.vmap(layout.set_command)(obs["state"], target)
        action = jax.vmap(fns.policy, in_axes=(None, 0))(params_im, o)
        return action, target, carry, {"dream": o[:, None]}

    return Controller(lambda n: jnp.zeros(()), act)


def expert_controller(policy: Policy, weights: dict) -> Controller:
    layout, actor = layout_of(policy), policy.make_act(**weights)

    def act(carry, obs, target, key):
        obs = dict(obs, state=jax.vmap(layout.set_command)(obs["state"], target))
        return actor(obs, key), target, carry, {"dream": obs["state"][:, None]}

    return Controller(lambda n: jnp.zeros(()), act)


def rate_limited(controller: Controller, rate: float) -> Controller:
    """``controller`` given the target through a slew-rate limit: from zeros (a robot at rest), each
    step's target moves at most ``rate`` per axis towards the real one: a command filter in front
    of the planner or a policy, the same for each so that they compare under equal commands."""

    def init(n):
        return (controller.init(n), jnp.zeros((n, 3)))

    def act(carry, obs, target, key):
        inner, last = carry
        ramped = last + jnp.clip(target - last, -rate, rate)
        action, command, inner, extras = controller.act(inner, obs, ramped, key)
        return action, command, (inner, ramped), extras

    return Controller(init, act)


def closed_loop(
    env: Go1Env,
    controller: Controller,
    target: jax.Array,
    key: jax.Array,
    steps: int,
    num_envs: int = 1,
    constraints: Mapping[str, Constraint] | None = None,
) -> dict[str, jax.Array]:
    """Run ``steps`` policy steps; returns time-major records (see the module docstring)."""
    constraints = dict(constraints or {})
    layout = env.layout
    target = jnp.broadcast_to(jnp.asarray(target, jnp.float32), (num_envs, 3))
    k_reset, key = jax.random.split(key)
    state = jax.vmap(env.reset)(jax.random.split(k_reset, num_envs))
    hold = lambda s: s.replace(task=s.task.replace(command=target))  # noqa: E731
    state = hold(state)

    def step(carry, k):
        state, c = carry
        action, command, c, extras = controller.act(c, state.obs, target, k)
        nxt = jax.vmap(env.step)(state, action)
        o_next = jax.vmap(env.clean_observation)(nxt)  # the noise-free o_{t+1}, under the env's own command
        nxt = hold(nxt)
        roll, pitch = roll_pitch(o_next[:, layout.gravity])
        rec = {
            "obs": state.obs["state"],
            "next_obs": o_next,
            "action": action,
            "command": command,
            "dream": extras["dream"],
            "velocity": nxt.obs["velocity"],
            "yaw_rate": nxt.pipeline_state.qvel[:, 5],
            "roll": roll,
            "pitch": pitch,
            "q": nxt.pipeline_state.qpos[:, 7:],
            "qpos": nxt.pipeline_state.qpos,
            "fall": nxt.metrics["episode/fall"],
            "reward": nxt.reward,
        }
        rec.update({f"plan/{k}": v for k, v in extras.items() if k != "dream"})
        for name, con in constraints.items():
            rec[f"constraint/{name}"] = jax.vmap(lambda o, a, nu, con=con: jnp.max(con(o, a, nu)))(
                o_next, action, command
            )
        return (nxt, c), rec

    _, records = jax.lax.scan(step, (state, controller.init(num_envs)), jax.random.split(key, steps))
    return records
