"""Constrained MPPI over a learned model (paper Algorithm 1), pure and jitted; vmap it over robots.

``plan(params, plan_state, obs, target_command, key) -> (action, command, plan_state, info)``
optimizes an action sequence a_{t:t+H} and one twist command nu_cmd held over the horizon:

    max  sum_k gamma^k r(o_k, a_k) + gamma^H V(o_H) - lambda C,   C = sum_k gamma^k sum_c max(c(o_k, a_k, nu), 0)

with o_{k+1} = d(o_k, a_k) and nu substituted into every dreamed observation. Samples whose C
exceeds ``constraint_budget`` are kept out of the elite set; when fewer than ``num_elites`` are
feasible the least-violating samples fill it, so the result is always finite. The model is any
four pure functions (`ModelFns`); `InternalModel` supplies the NLM Dreamer's, the ones training uses.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from piploco.config import ConfigError, _check
from piploco.go1.constants import JOINT_RANGE, NOMINAL_Q

Constraint = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]
"""c(o, a, nu) -> g [...]: satisfied where g <= 0; the violation is max(g, 0) summed."""


@dataclass(frozen=True)
class PlannerConfig:
    """Algorithm 1's settings; defaults are the paper's Table I."""

    horizon: int = 10
    """Planning horizon H."""
    iterations: int = 6
    """MPPI iterations N."""
    num_samples: int = 500
    """Gaussian samples M."""
    num_policy_samples: int = 30
    """Cloned-policy samples M_pi."""
    num_elites: int = 60
    """Elite set size."""
    gamma: float = 0.99
    """Discount."""
    constraint_weight: float = 1.0
    """lambda."""
    momentum: float = 0.95
    """beta: weight of the new elite fit."""
    temperature: float = 0.5
    """Elite weights softmax(temperature * (R - R_max))."""
    constraint_budget: float = 0.0
    """b: samples with C <= b are feasible."""
    init_std: float = 0.5
    """Action std at t = 0."""
    min_std: float = 0.05
    """Lower clip of the action and command std."""
    max_std: float = 2.0
    """Upper clip of the action and command std."""
    command_std: float = 0.3
    """Initial std of the command samples around the target command."""
    policy_noise: float = 0.1
    """Gaussian noise on the cloned policy's samples (the first stays noise-free)."""
    sample_output: bool = True
    """Return an action sampled from N(mu, sigma) (paper); False returns the mean."""
    unroll: bool = False
    """Unroll the horizon and iteration loops (lax.scan unroll=H and N): one straight-line program
    with no device loop (a GPU while loop reads its condition back to the host every trip) and more
    fusion for XLA, at a longer compile; same numbers. For latency-bound single-robot planning."""

    def validate(self) -> None:
        _check(self.horizon >= 1 and self.iterations >= 1, "planner.horizon and iterations must be >= 1")
        _check(self.num_samples >= 1 and self.num_policy_samples >= 0, "planner sample counts must be >= 1 / >= 0")
        _check(
            1 <= self.num_elites <= self.num_samples + self.num_policy_samples,
            f"planner.num_elites must be in 1..{self.num_samples + self.num_policy_samples}, got {self.num_elites}",
        )
        _check(0 < self.gamma <= 1 and 0 <= self.momentum <= 1, "planner.gamma in (0, 1], momentum in [0, 1]")
        _check(self.temperature > 0 and self.constraint_weight >= 0, "planner.temperature > 0, constraint_weight >= 0")
        _check(0 < self.min_std <= self.max_std, "planner.min_std must be in (0, max_std]")
        _check(self.init_std > 0 and self.command_std >= 0 and self.policy_noise >= 0, "planner stds must be >= 0")


class ModelFns(NamedTuple):
    """The model the planner optimizes over; each takes the params first (``o``: [obs], ``a``: [A])."""

    dynamics: Callable  # (params, o, a) -> o'
    reward: Callable  # (params, o, a) -> []
    value: Callable  # (params, o) -> []
    policy: Callable  # (params, o) -> a


@struct.dataclass
class PlanState:
    """The warm start carried between calls (one robot)."""

    mean: jax.Array  # [H, A]
    std: jax.Array  # [H, A]
    cmd_mean: jax.Array  # [3]
    cmd_std: jax.Array  # [3]
    started: jax.Array  # [] bool: False until the first plan


@dataclass(frozen=True)
class ObsLayout:
    """Where things sit in o_t (HIMLoco order) and how they are scaled."""

    use_ang_vel: bool = True
    cmd_scale: tuple[float, float, float] = (2.0, 2.0, 0.25)
    dof_vel_scale: float = 0.05

    @property
    def _o(self) -> int:
        return 3 if self.use_ang_vel else 0

    @property
    def gravity(self) -> slice:
        return slice(3 + self._o, 6 + self._o)

    @property
    def dof_pos(self) -> slice:
        return slice(6 + self._o, 18 + self._o)

    @property
    def dof_vel(self) -> slice:
        return slice(18 + self._o, 30 + self._o)

    def set_command(self, obs: jax.Array, nu: jax.Array) -> jax.Array:
        return obs.at[:3].set(nu * jnp.asarray(self.cmd_scale))


# ---- constraints (compose freely; chosen at deployment) -------------------------------------------
def joint_position_limits(layout: ObsLayout, margin: float = 0.1) -> Constraint:
    """Joint angles stay ``margin`` rad inside the Go1's limits."""
    lo, hi = jnp.asarray(JOINT_RANGE[:, 0] + margin), jnp.asarray(JOINT_RANGE[:, 1] - margin)

    def c(o, a, nu):
        q = o[layout.dof_pos] + NOMINAL_Q
        return jnp.maximum(q - hi, lo - q)

    return c


def joint_velocity_limits(layout: ObsLayout, max_qd: float = 20.0) -> Constraint:
    def c(o, a, nu):
        return jnp.abs(o[layout.dof_vel] / layout.dof_vel_scale) - max_qd

    return c


def roll_pitch_bounds(layout: ObsLayout, max_roll: float = 0.3, max_pitch: float = 0.3) -> Constraint:
    """|roll| <= max_roll and |pitch| <= max_pitch (rad), from the projected gravity."""

    def c(o, a, nu):
        g = o[layout.gravity]
        roll = jnp.arctan2(g[1], -g[2])
        pitch = jnp.arctan2(g[0], -g[2])
        return jnp.stack([jnp.abs(roll) - max_roll, jnp.abs(pitch) - max_pitch])

    return c


def command_bounds(lo: Sequence[float], hi: Sequence[float]) -> Constraint:
    lo_, hi_ = jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32)

    def c(o, a, nu):
        return jnp.maximum(nu - hi_, lo_ - nu)

    return c


def total_violation(constraints: Sequence[Constraint], o, a, nu) -> jax.Array:
    if not constraints:
        return jnp.zeros(())
    return sum(jnp.sum(jnp.maximum(c(o, a, nu), 0.0)) for c in constraints)


# ---- the planner ----------------------------------------------------------------------------------
class Planner:
    """Algorithm 1 for one robot; ``jax.vmap(planner.plan, in_axes=(None, 0, 0, 0, 0))`` for a fleet."""

    def __init__(
        self,
        fns: ModelFns,
        action_size: int,
        config: PlannerConfig | None = None,
        constraints: Sequence[Constraint] = (),
        set_command: Callable[[jax.Array, jax.Array], jax.Array] | None = None,
        extra_reward: Callable[[jax.Array, jax.Array, jax.Array], jax.Array] | None = None,
        reward_weight: float = 1.0,
        action_bounds: tuple[float, float] = (-10.0, 10.0),
    ):
        config = config or PlannerConfig()
        config.validate()
        if not np.isfinite(reward_weight):
            raise ConfigError("planner reward_weight must be finite")
        self.fns, self.cfg, self.action_size = fns, config, action_size
        self.constraints = tuple(constraints)
        self.set_command = set_command or ObsLayout().set_command
        self.extra_reward = extra_reward
        self.reward_weight = reward_weight
        self.action_bounds = action_bounds

    @property
    def _unroll(self) -> int:
        return self.cfg.horizon if self.cfg.unroll else 1

    def init_state(self) -> PlanState:
        H, A = self.cfg.horizon, self.action_size
        return PlanState(
            mean=jnp.zeros((H, A)),
            std=jnp.full((H, A), self.cfg.init_std, jnp.float32),
            cmd_mean=jnp.zeros(3),
            cmd_std=jnp.full(3, self.cfg.command_std, jnp.float32),
            started=jnp.zeros((), bool),
        )

    def policy_rollout(self, params, obs, nu, noise):
        """Actions [H, A] of the cloned policy dreamed through the dynamics from ``obs`` under ``nu``."""

        def step(o, eps):
            o = self.set_command(o, nu)
            a = self.fns.policy(params, o) + eps
            return self.fns.dynamics(params, o, a), a

        _, actions = jax.lax.scan(step, obs, noise, unroll=self._unroll)
        return actions

    def evaluate(self, params, obs, actions, nu):
        """(return R, violation C, dreamed observations [H+1, obs]) of one candidate."""
        cfg = self.cfg

        def step(carry, a):
            o, disc = carry
            o = self.set_command(o, nu)
            r = self.reward_weight * self.fns.reward(params, o, a)
            if self.extra_reward is not None:
                r = r + self.extra_reward(o, a, nu)
            c = total_violation(self.constraints, o, a, nu)
            return (self.fns.dynamics(params, o, a), disc * cfg.gamma), (disc * r, disc * c, o)

        (o_h, disc), (rs, cs, traj) = jax.lax.scan(step, (obs, jnp.ones(())), actions, unroll=self._unroll)
        o_h = self.set_command(o_h, nu)
        violation = jnp.sum(cs)
        ret = jnp.sum(rs) + disc * self.fns.value(params, o_h) - cfg.constraint_weight * violation
        return ret, violation, jnp.concatenate([traj, o_h[None]])

    def evaluate_batch(self, params, obs, acts, cmds, p_cmds, noise):
        """(returns [M+P], violations [M+P], actions [M+P, H, A]) of M given candidates ``acts``
        [M, H, A] under ``cmds`` [M, 3] and P cloned-policy candidates (commands ``p_cmds`` [P, 3],
        action noise [P, H, A]), dreamed together in one scan over the horizon.

        Each step runs the cloned policy on the P policy rows, then dynamics, reward and constraints
        on all M + P rows at once: H dependent model steps per iteration instead of 2H for rolling
        the policy out first and evaluating after. Policy actions are clipped to the action bounds
        before the dynamics sees them, as every candidate's are. Equal to `evaluate` on each row.
        """
        cfg = self.cfg
        lo, hi = self.action_bounds
        M, P = acts.shape[0], p_cmds.shape[0]
        nus = jnp.concatenate([cmds, p_cmds])
        set_cmd = jax.vmap(self.set_command)
        policy = jax.vmap(self.fns.policy, in_axes=(None, 0))
        dynamics = jax.vmap(self.fns.dynamics, in_axes=(None, 0, 0))
        reward = jax.vmap(self.fns.reward, in_axes=(None, 0, 0))
        violation = jax.vmap(lambda o, a, nu: total_violation(self.constraints, o, a, nu))

        def step(carry, xs):
            o, disc = carry
            a_given, eps = xs
            o = set_cmd(o, nus)
            a_pol = jnp.clip(policy(params, o[M:]) + eps, lo, hi)
            a = jnp.concatenate([a_given, a_pol])
            r = self.reward_weight * reward(params, o, a)
            if self.extra_reward is not None:
                r = r + jax.vmap(self.extra_reward)(o, a, nus)
            c = violation(o, a, nus)
            return (dynamics(params, o, a), disc * cfg.gamma), (disc * r, disc * c, a_pol)

        o0 = jnp.broadcast_to(obs, (M + P, obs.shape[-1]))
        xs = (jnp.swapaxes(acts, 0, 1), jnp.swapaxes(noise, 0, 1))
        (o_h, disc), (rs, cs, a_pol) = jax.lax.scan(step, (o0, jnp.ones(())), xs, unroll=self._unroll)
        viol = jnp.sum(cs, axis=0)
        ret = jnp.sum(rs, axis=0) + disc * jax.vmap(self.fns.value, in_axes=(None, 0))(params, set_cmd(o_h, nus))
        ret = ret - cfg.constraint_weight * viol
        return ret, viol, jnp.concatenate([acts, jnp.swapaxes(a_pol, 0, 1)])

    def _warm_start(self, params, state: PlanState, obs, target) -> PlanState:
        H = self.cfg.horizon
        cold = PlanState(
            mean=self.policy_rollout(params, obs, target, jnp.zeros((H, self.action_size))),
            std=jnp.full((H, self.action_size), self.cfg.init_std, jnp.float32),
            cmd_mean=target,
            cmd_std=jnp.full(3, self.cfg.command_std, jnp.float32),
            started=jnp.ones((), bool),
        )
        return jax.tree.map(lambda a, b: jnp.where(state.started, a, b), state, cold)

    def plan(self, params, state: PlanState, obs: jax.Array, target_command: jax.Array, key: jax.Array):
        """One planning step for one robot: obs [obs], target_command [3]."""
        cfg = self.cfg
        H, A, M, P = cfg.horizon, self.action_size, cfg.num_samples, cfg.num_policy_samples
        lo, hi = self.action_bounds
        state = self._warm_start(params, state, obs, target_command)
        mean, std, cmd_mean, cmd_std = state.mean, state.std, state.cmd_mean, state.cmd_std

        def iteration(carry, k):
            mean, std, cmd_mean, cmd_std = carry
            k_a, k_c, k_p, k_pc = jax.random.split(k, 4)
            acts = jnp.clip(mean + std * jax.random.normal(k_a, (M, H, A)), lo, hi)
            cmds = cmd_mean + cmd_std * jax.random.normal(k_c, (M, 3))
            p_cmds = (cmd_mean + cmd_std * jax.random.normal(k_pc, (P, 3))).at[0].set(cmd_mean)
            noise = (cfg.policy_noise * jax.random.normal(k_p, (P, H, A))).at[0].set(0.0)
            ret, viol, acts = self.evaluate_batch(params, obs, acts, cmds, p_cmds, noise)
            cmds = jnp.concatenate([cmds, p_cmds])
            ret = jnp.where(jnp.isfinite(ret), ret, -1e30)
            viol = jnp.where(jnp.isfinite(viol), viol, 1e30)
            feasible = viol <= cfg.constraint_budget
            # Feasible samples rank by return above every infeasible one; those rank by least violation.
            rank_key = jnp.where(feasible, ret, -1e20 - viol)
            _, idx = jax.lax.top_k(rank_key, cfg.num_elites)
            e_ret, e_acts, e_cmds = ret[idx], acts[idx], cmds[idx]
            w = jax.nn.softmax(cfg.temperature * (e_ret - jnp.max(e_ret)))
            mu = jnp.einsum("e,eha->ha", w, e_acts)
            sig = jnp.sqrt(jnp.einsum("e,eha->ha", w, jnp.square(e_acts - mu)))
            c_mu = w @ e_cmds
            c_sig = jnp.sqrt(w @ jnp.square(e_cmds - c_mu))
            b = cfg.momentum
            mean = b * mu + (1 - b) * mean
            std = jnp.clip(b * sig + (1 - b) * std, cfg.min_std, cfg.max_std)
            cmd_mean = b * c_mu + (1 - b) * cmd_mean
            cmd_std = jnp.clip(b * c_sig + (1 - b) * cmd_std, cfg.min_std, cfg.max_std)
            stats = {"n_feasible": jnp.sum(feasible), "best_return": e_ret[0], "best_violation": viol[idx[0]]}
            return (mean, std, cmd_mean, cmd_std), stats

        key, k_iter, k_out = jax.random.split(key, 3)
        (mean, std, cmd_mean, cmd_std), stats = jax.lax.scan(
            iteration,
            (mean, std, cmd_mean, cmd_std),
            jax.random.split(k_iter, cfg.iterations),
            unroll=cfg.iterations if cfg.unroll else 1,
        )
        first = mean[0] + std[0] * jax.random.normal(k_out, (A,)) if cfg.sample_output else mean[0]
        action = jnp.clip(first, lo, hi)
        ret, viol, traj = self.evaluate(params, obs, mean, cmd_mean)
        info = {
            "dream": traj,  # [H+1, obs] of the final mean plan
            "return": ret,
            "violation": viol,
            "n_feasible": stats["n_feasible"][-1],
            "mean": mean,
        }
        # Warm start for the next call: shift one step, repeat the last.
        shift = lambda x: jnp.concatenate([x[1:], x[-1:]])  # noqa: E731
        new_state = PlanState(shift(mean), shift(std), cmd_mean, cmd_std, jnp.ones((), bool))
        return action, cmd_mean, new_state, info


def flops_per_plan(cfg: PlannerConfig, layer_sizes: dict[str, Sequence[int]]) -> float:
    """Multiply-adds x 2 of one plan, from each network's layer widths (input first, output last)."""

    def mlp(sizes):
        return 2 * sum(a * b for a, b in zip(sizes[:-1], sizes[1:]))

    dyn, rew, val, pol = (mlp(layer_sizes[k]) for k in ("dynamics", "reward", "value", "policy"))
    n_eval = cfg.num_samples + cfg.num_policy_samples
    # `evaluate_batch`: dynamics + reward on every candidate, the policy on the policy candidates.
    per_iter = n_eval * (cfg.horizon * (dyn + rew) + val) + cfg.num_policy_samples * cfg.horizon * pol
    warm = cfg.horizon * (pol + dyn)
    final = cfg.horizon * (dyn + rew) + val
    return float(cfg.iterations * per_iter + warm + final)


def export_planner(planner: Planner, params, batch: int | None = None, obs_size: int = 45) -> bytes:
    """Serialize the jitted planner with ``params`` baked in (jax.export); batch None = one robot.

    The exported function works on plain arrays (no piploco types), so the blob runs anywhere jax
    does; `load_exported` wraps it back into the ``plan`` signature.
    """
    from jax import export

    def flat(mean, std, cmd_mean, cmd_std, started, obs, cmd, key):
        st = PlanState(mean, std, cmd_mean, cmd_std, started)
        action, command, new, info = planner.plan(params, st, obs, cmd, key)
        return action, command, tuple(jax.tree.leaves(new)), info

    fn = flat if batch is None else jax.vmap(flat)
    lead = () if batch is None else (batch,)
    spec = lambda x: jax.ShapeDtypeStruct(lead + x.shape, x.dtype)  # noqa: E731
    args = (
        *(spec(x) for x in jax.tree.leaves(planner.init_state())),
        jax.ShapeDtypeStruct(lead + (obs_size,), jnp.float32),
        jax.ShapeDtypeStruct(lead + (3,), jnp.float32),
        spec(jax.random.PRNGKey(0)),
    )
    return export.export(jax.jit(fn))(*args).serialize()


def load_exported(blob: bytes) -> Callable:
    """The exported planner as ``(plan_state, obs, target_command, key) -> (action, command, plan_state, info)``.

    Needs only jax and this module's `PlanState` (or any object with its five fields)."""
    from jax import export

    call = export.deserialize(bytearray(blob)).call

    def run(plan_state, obs, target_command, key):
        leaves = (plan_state.mean, plan_state.std, plan_state.cmd_mean, plan_state.cmd_std, plan_state.started)
        action, command, new, info = call(*leaves, obs, target_command, key)
        return action, command, PlanState(*new), info

    return run
