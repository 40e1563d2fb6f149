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
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from piploco.config import ConfigError, PlannerConfig
from piploco.go1.constants import JOINT_RANGE
from piploco.go1.obs import ObsLayout, roll_pitch
from piploco.rewards import tracking_kernel

Constraint = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]
"""c(o, a, nu) -> g [...]: satisfied where g <= 0; the violation is max(g, 0) summed."""


class ModelFns(NamedTuple):
    """The model the planner optimizes over; each takes the params first (``o``: [obs], ``a``: [A])."""

    dynamics: Callable  # (params, o, a) -> o'
    reward: Callable  # (params, o, a) -> []
    value: Callable  # (params, o) -> []
    policy: Callable  # (params, o) -> a
    # Optional: params -> params, run once per plan (e.g. `InternalModel.stack_heads`), and
    # (params, o, a) -> (o', r) on those params, used instead of dynamics and reward in the search.
    prepare: Callable | None = None
    dynamics_reward: Callable | None = None
    # Optional, row-batched (``PlannerConfig.kernel='pallas'``): (params, o [n, obs]) -> a [n, A] and
    # (params, o [n, obs], a [n, A]) -> (o' [n, obs], r [n]), one fused kernel each on ``prepare``'s params.
    policy_rows: Callable | None = None
    dynamics_reward_rows: Callable | None = None
    # Optional (``kernel_form='horizon'``): (params, o [n, obs], a [n, A]) -> r [n] in one fused kernel, and
    # `InternalModel.rollout_rows`: a whole dreamed horizon of n rows in one kernel.
    reward_rows: Callable | None = None
    rollout_rows: Callable | None = None


@struct.dataclass
class PlanState:
    """The warm start carried between calls (one robot)."""

    mean: jax.Array  # [H, A]
    std: jax.Array  # [H, A]
    cmd_mean: jax.Array  # [3]
    cmd_std: jax.Array  # [3]
    started: jax.Array  # [] bool: False until the first plan
    predicted: jax.Array  # [obs] the applied plan's dreamed o_{t+1} ([0] without an ``obs_size``)


# ---- constraints (compose freely; chosen at deployment) -------------------------------------------
def joint_position_limits(layout: ObsLayout, margin: float = 0.1) -> Constraint:
    """Joint angles stay ``margin`` rad inside the Go1's limits."""
    lo, hi = jnp.asarray(JOINT_RANGE[:, 0] + margin), jnp.asarray(JOINT_RANGE[:, 1] - margin)

    def c(o, a, nu):
        q = layout.joint_angles(o)
        return jnp.maximum(q - hi, lo - q)

    return c


def joint_limit_distance(layout: ObsLayout) -> Callable[[jax.Array], jax.Array]:
    """o -> [12]: each joint's distance (rad) to its nearer Go1 limit (negative outside the range),
    the Planner's ``limit_distance`` for ``search_near_limit`` (the Go1's actions are its joints')."""
    lo, hi = jnp.asarray(JOINT_RANGE[:, 0]), jnp.asarray(JOINT_RANGE[:, 1])

    def d(o):
        q = layout.joint_angles(o)
        return jnp.minimum(q - lo, hi - q)

    return d


def joint_velocity_limits(layout: ObsLayout, max_qd: float = 20.0) -> Constraint:
    def c(o, a, nu):
        return jnp.abs(layout.joint_velocities(o)) - max_qd

    return c


def tilt(layout: ObsLayout) -> Callable[[jax.Array], jax.Array]:
    """o -> [abs(roll), abs(pitch)] from the projected gravity: the default ``guard``."""

    def g(o):
        return jnp.abs(jnp.stack(roll_pitch(o[layout.gravity])))

    return g


def roll_pitch_bounds(layout: ObsLayout, max_roll: float = 0.3, max_pitch: float = 0.3) -> Constraint:
    """|roll| <= max_roll and |pitch| <= max_pitch (rad), from the projected gravity."""

    abs_tilt, bound = tilt(layout), jnp.asarray([max_roll, max_pitch], jnp.float32)

    def c(o, a, nu):
        return abs_tilt(o) - bound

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
def rank_elites(ret: jax.Array, viol: jax.Array, num_elites: int, budget: float) -> tuple[jax.Array, jax.Array]:
    """(indices of the ``num_elites`` best samples, feasible mask): the feasible (C <= b) by
    return, best first, then the infeasible by violation, least first.

    An exact lexicographic sort: an offset such as ``-1e20 - C`` loses C to float32 rounding, which
    made every infeasible sample tie.
    """
    feasible = viol <= budget
    secondary = jnp.where(feasible, -ret, viol)
    order = jnp.lexsort((secondary, jnp.logical_not(feasible)))
    return order[:num_elites], feasible


def slot_writes(set_command, set_last_action, obs_size: int, action_size: int) -> tuple[np.ndarray, ...]:
    """``set_command`` and ``set_last_action`` as the slot writes the 'horizon' kernel applies:
    (keep [obs], keep_la [obs], place [A, obs], c_la [obs]) such that set_command(o, nu) = o * keep +
    set_command(0, nu) and set_last_action(o, a) = o * keep_la + a @ place + c_la, each keep 0 or 1
    (checked on random inputs; a `ConfigError` otherwise)."""
    z, one, zc, za = np.zeros(obs_size), np.ones(obs_size), np.zeros(3), np.zeros(action_size)
    f64 = lambda x: np.asarray(x, np.float64)  # noqa: E731
    keep = f64(set_command(one, zc)) - f64(set_command(z, zc))
    c_la = f64(set_last_action(z, za))
    keep_la = f64(set_last_action(one, za)) - c_la
    place = np.stack([f64(set_last_action(z, e)) - c_la for e in np.eye(action_size)])
    rng = np.random.default_rng(0)
    o, nu, a = rng.normal(size=obs_size), rng.normal(size=3), rng.normal(size=action_size)
    ok = all(np.isin(k, (0.0, 1.0)).all() for k in (keep, keep_la))
    ok &= np.allclose(f64(set_command(o, nu)), o * keep + f64(set_command(z, nu)), atol=1e-5)
    ok &= np.allclose(f64(set_last_action(o, a)), o * keep_la + a @ place + c_la, atol=1e-5)
    if not ok:
        raise ConfigError(
            "planner.kernel_form 'horizon' needs set_command and set_last_action that write slots "
            "(o * keep + what they write, keep 0 or 1)"
        )
    return tuple(x.astype(np.float32) for x in (keep, keep_la, place, c_la))


class Planner:
    """Algorithm 1 for one robot; ``jax.vmap(planner.plan, in_axes=(None, 0, 0, 0, 0))`` for a fleet.

    ``set_command(o, nu)`` writes a command into an observation and ``set_last_action(o, a)`` the
    action taken into a dreamed next observation (`ObsLayout` has both; None leaves o as it is).
    ``tracking_scales`` (lin, ang) are the per-step weights of the env's two tracking rewards, in
    the model's reward units (the run's reward scales times dt); the command governor uses them.
    ``guard(o) -> [G]``: quantities whose dreamed peak the plan may not raise above the policy
    plan's by more than ``tilt_guard`` (`tilt` gives abs roll and pitch; a negative margin asks for a
    lower peak than the policy plan's).
    ``limit_distance(o) -> [A]``: how far each action dimension's joint is from its limit in o (rad),
    for ``search_near_limit`` (`joint_limit_distance` for the Go1).
    """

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
        set_last_action: Callable[[jax.Array, jax.Array], jax.Array] | None = None,
        tracking_scales: tuple[float, float] = (0.0, 0.0),
        obs_size: int | None = None,
        guard: Callable[[jax.Array], jax.Array] | None = None,
        limit_distance: Callable[[jax.Array], jax.Array] | None = None,
    ):
        config = config or PlannerConfig()
        config.validate()
        for name in ("tilt_guard", "tilt_gate"):
            if getattr(config, name) is not None and guard is None:
                raise ConfigError(f"planner.{name} needs the Planner's guard (make_planner passes abs roll and pitch)")
        self.guard = guard
        if config.search_near_limit is not None and limit_distance is None:
            raise ConfigError(
                "planner.search_near_limit needs the Planner's limit_distance (make_planner passes the joint limits)"
            )
        self.limit_distance = limit_distance
        for name in ("model_error_gate", "constraint_offset"):
            if getattr(config, name) > 0 and obs_size is None:
                raise ConfigError(f"planner.{name} needs the Planner's obs_size (make_planner passes it)")
        self.obs_size = obs_size
        if not np.isfinite(reward_weight) or not np.all(np.isfinite(tracking_scales)):
            raise ConfigError("planner reward_weight and tracking_scales must be finite")
        if config.searched_actions is not None and max(config.searched_actions) >= action_size:
            raise ConfigError(
                f"planner.searched_actions {config.searched_actions} must index the {action_size} action dimensions"
            )
        if config.kernel == "pallas" and (fns.policy_rows is None or fns.dynamics_reward_rows is None):
            raise ConfigError(
                "planner.kernel 'pallas' needs ModelFns' policy_rows and dynamics_reward_rows (make_planner has them)"
            )
        self.horizon_kernel = config.kernel == "pallas" and config.kernel_form == "horizon"
        if self.horizon_kernel and (fns.rollout_rows is None or fns.reward_rows is None):
            raise ConfigError(
                "planner.kernel_form 'horizon' needs ModelFns' rollout_rows and reward_rows (make_planner has them)"
            )
        self.fns, self.cfg, self.action_size = fns, config, action_size
        self.constraints = tuple(constraints)
        self.set_command = set_command or ObsLayout().set_command
        self.set_last_action = set_last_action or (lambda o, a: o)
        self._slots: dict[int, tuple] = {}
        if self.horizon_kernel and obs_size is not None:  # checked here, else at the first plan's trace
            self.slots(obs_size)
        self.extra_reward = extra_reward
        self.reward_weight = reward_weight
        self.action_bounds = action_bounds
        self.tracking_scales = tuple(float(x) for x in tracking_scales)

    def slots(self, obs_size: int) -> tuple:
        """`slot_writes` of this planner's set_command and set_last_action (the 'horizon' kernel's),
        computed once per observation size."""
        if obs_size not in self._slots:
            with jax.ensure_compile_time_eval():
                self._slots[obs_size] = slot_writes(self.set_command, self.set_last_action, obs_size, self.action_size)
        return self._slots[obs_size]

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
            predicted=jnp.zeros(self.obs_size or 0),
        )

    def prediction_error(self, state: PlanState, obs: jax.Array) -> jax.Array:
        """d = o_t - o^_t: the observed o_t minus the last call's dreamed o_{t+1}, the command slots
        zeroed ([obs] zeros before the first plan; [0] without an ``obs_size``)."""
        if self.obs_size is None:
            return jnp.zeros(0)
        zero = jnp.zeros(3)
        err = self.set_command(obs, zero) - self.set_command(state.predicted, zero)
        return jnp.where(state.started, err, 0.0)

    def policy_rollout(self, params, obs, nu, noise, dream=False):
        """Actions [H, A] of the cloned policy dreamed through the dynamics from ``obs`` under ``nu``
        (with ``dream``: and the dreamed o_{t+1..t+H} [H, obs], ``nu`` in their command slots as in
        `evaluate_batch`'s dreams)."""
        lo, hi = self.action_bounds
        if self.horizon_kernel:  # one kernel: a single policy row
            fill = self.set_command(jnp.zeros((1, obs.shape[-1])), nu)
            slots = (fill, *self.slots(obs.shape[-1]))
            traj, acts, o_h = self.fns.rollout_rows(params, obs[None], noise[:, None], 0, slots, (lo, hi))
            return (acts[:, 0], jnp.concatenate([traj[1:, 0], o_h])) if dream else acts[:, 0]

        def step(o, eps):
            o = self.set_command(o, nu)
            a = jnp.clip(self.fns.policy(params, o) + eps, lo, hi)
            o_next = self.set_last_action(self.fns.dynamics(params, o, a), a)
            return o_next, (a, self.set_command(o_next, nu))

        _, (actions, dreamed) = jax.lax.scan(step, obs, noise, unroll=self._unroll)
        return (actions, dreamed) if dream else actions

    def guard_peaks(self, dreamed: jax.Array) -> jax.Array:
        """Peaks [G] of the guarded quantities over dreamed observations [H, obs]."""
        return jnp.max(jax.vmap(self.guard)(dreamed), 0)

    def guard_excess(self, dreams: jax.Array, reference: jax.Array) -> jax.Array:
        """sum_g max(peak_g - reference_g - tilt_guard, 0) per candidate: how far each dream's peak of
        the guarded quantities over o_{t+1..t+H} (``dreams`` [n, H+1, obs]) rises above ``reference``
        [G] (the policy plan's peaks) beyond the margin; 0 is what the tilt guard accepts."""
        peaks = jax.vmap(self.guard_peaks)(dreams[:, 1:])  # [n, G]
        return jnp.sum(jnp.maximum(peaks - reference - self.cfg.tilt_guard, 0.0), -1)

    def governor(self, nu: jax.Array, target: jax.Array) -> jax.Array:
        """sum_k gamma^k r_track(nu vs target): the reward of tracking nu_tgt if nu were tracked
        exactly, over the infinite horizon (nu is held), in the model's reward units."""
        cfg = self.cfg
        if cfg.command_weight == 0 or self.tracking_scales == (0.0, 0.0):
            return jnp.zeros(nu.shape[:-1])
        w_lin, w_ang = self.tracking_scales
        per_step = w_lin * tracking_kernel(nu[..., :2], target[:2]) + w_ang * tracking_kernel(nu[..., 2:], target[2:])
        tail = 1.0 / (1.0 - cfg.gamma) if cfg.gamma < 1 else float(cfg.horizon)
        return cfg.command_weight * tail * per_step

    def command_violation(self, nu: jax.Array, target: jax.Array) -> jax.Array:
        """The trust region's violation sum(max(|nu - nu_tgt| - delta, 0)) (0 when it is off)."""
        if self.cfg.trust_region <= 0:
            return jnp.zeros(nu.shape[:-1])
        return jnp.sum(jnp.maximum(jnp.abs(nu - target) - self.cfg.trust_region, 0.0), -1)

    def evaluate_batch(self, params, obs, acts, cmds, p_cmds, noise, target=None, prior=None, offset=None):
        """(returns [M+P], violations [M+P], actions [M+P, H, A], dreams [M+P, H+1, obs]) of M given
        candidates ``acts`` [M, H, A] under ``cmds`` [M, 3] and P cloned-policy candidates (commands
        ``p_cmds`` [P, 3], action noise [P, H, A]), dreamed together in one scan over the horizon.

        Each step runs the cloned policy on the P policy rows, then dynamics, reward and constraints
        on all M + P rows at once: H dependent model steps per iteration instead of 2H for rolling
        the policy out first and evaluating after. Policy actions are clipped to the action bounds
        before the dynamics sees them, as every candidate's are. Constraints are evaluated on the
        predicted observations o_{t+1..t+H} (the current one is the same for every candidate), the
        dream's previous-action slot holds the action taken, with a ``target`` the return includes
        the command governor and the violation the trust region, and with a ``prior`` [H, A] (the
        policy plan) the return pays ``action_prior`` for the distance from it, and with an
        ``offset`` [obs] the constraints see each dreamed observation plus it (offset-free
        constraints). Equal to `evaluate` on each row. With ``kernel_form='horizon'`` the dream is one
        kernel instead of the scan (`_dream_horizon`), with the same results up to the matmuls'
        summation order.
        """
        cfg = self.cfg
        nus = jnp.concatenate([cmds, p_cmds])
        violation = jax.vmap(lambda o, a, nu: total_violation(self.constraints, o, a, nu))
        if self.horizon_kernel:
            rs, cs, a_pol, traj, o_h, disc = self._dream_horizon(params, obs, acts, noise, nus, offset, violation)
        else:
            rs, cs, a_pol, traj, o_h, disc = self._dream_steps(params, obs, acts, noise, nus, offset, violation)
        viol = jnp.sum(cs, axis=0)
        with jax.named_scope("value"):
            ret = jnp.sum(rs, axis=0) + disc * jax.vmap(self.fns.value, in_axes=(None, 0))(params, o_h)
        all_acts = jnp.concatenate([acts, jnp.swapaxes(a_pol, 0, 1)])
        if target is not None:
            viol = viol + self.command_violation(nus, target)
            ret = ret + self.governor(nus, target)
        if prior is not None and cfg.action_prior > 0:
            disc_h = cfg.gamma ** jnp.arange(acts.shape[1])
            ret = ret - cfg.action_prior * jnp.einsum("h,nh->n", disc_h, jnp.sum(jnp.square(all_acts - prior), -1))
        ret = ret - cfg.constraint_weight * viol
        dreams = jnp.concatenate([jnp.swapaxes(traj, 0, 1), o_h[:, None]], 1)
        return ret, viol, all_acts, dreams

    def _dream_horizon(self, params, obs, acts, noise, nus, offset, violation):
        """`_dream_steps`' outputs through the 'horizon' kernel: the dynamics and the cloned policy over
        the whole horizon in one kernel (`InternalModel.rollout_rows`), then the reward network on
        every step's rows at once and the constraints on every step's next observation."""
        cfg = self.cfg
        (M, H, _), n = acts.shape, nus.shape[0]
        fill = jax.vmap(self.set_command)(jnp.zeros((n, obs.shape[-1])), nus)
        o0 = jnp.broadcast_to(obs, (n, obs.shape[-1]))
        given = jnp.concatenate([jnp.swapaxes(acts, 0, 1), jnp.swapaxes(noise, 0, 1)], 1)  # [H, n, A]
        with jax.named_scope("dynamics"):
            slots = (fill, *self.slots(obs.shape[-1]))
            traj, a, o_h = self.fns.rollout_rows(params, o0, given, M, slots, self.action_bounds)
        with jax.named_scope("reward"):
            flat = lambda x: x.reshape(H * n, x.shape[-1])  # noqa: E731
            r = self.reward_weight * self.fns.reward_rows(params, flat(traj), flat(a)).reshape(H, n)
            if self.extra_reward is not None:
                r = r + jax.vmap(jax.vmap(self.extra_reward), in_axes=(0, 0, None))(traj, a, nus)
        o_next = jnp.concatenate([traj[1:], o_h[None]])  # the command written, as the steps' carry has it
        with jax.named_scope("constraints"):
            c = jax.vmap(violation, in_axes=(0, 0, None))(o_next if offset is None else o_next + offset, a, nus)
        disc = jnp.concatenate([jnp.ones(1), jnp.cumprod(jnp.full(H, cfg.gamma, jnp.float32))])
        return disc[:H, None] * r, disc[:H, None] * c, a[:, M:], traj, o_h, disc[H]

    def _dream_steps(self, params, obs, acts, noise, nus, offset, violation):
        """The dream of `evaluate_batch`'s rows, one model step after another: (discounted rewards
        [H, n], discounted violations [H, n], the policy rows' actions [H, P, A], o per step [H, n, obs],
        o after the last step [n, obs], gamma^H)."""
        cfg = self.cfg
        lo, hi = self.action_bounds
        M = acts.shape[0]
        set_cmd = jax.vmap(self.set_command)
        if cfg.kernel == "pallas":  # one fused kernel per network stack and step
            policy, dyn_rew = self.fns.policy_rows, self.fns.dynamics_reward_rows
        else:
            policy = jax.vmap(self.fns.policy, in_axes=(None, 0))
            if self.fns.dynamics_reward is not None:
                dyn_rew = jax.vmap(self.fns.dynamics_reward, in_axes=(None, 0, 0))
            else:
                dynamics = jax.vmap(self.fns.dynamics, in_axes=(None, 0, 0))
                reward = jax.vmap(self.fns.reward, in_axes=(None, 0, 0))
                dyn_rew = lambda p, o, a: (dynamics(p, o, a), reward(p, o, a))  # noqa: E731

        def step(carry, xs):
            o, disc = carry
            a_given, eps = xs
            o = set_cmd(o, nus)
            with jax.named_scope("policy"):
                a_pol = jnp.clip(policy(params, o[M:]) + eps, lo, hi)
            a = jnp.concatenate([a_given, a_pol])
            with jax.named_scope("dynamics"):
                o_model, r = dyn_rew(params, o, a)
                o_next = set_cmd(jax.vmap(self.set_last_action)(o_model, a), nus)
            with jax.named_scope("reward"):
                r = self.reward_weight * r
                if self.extra_reward is not None:
                    r = r + jax.vmap(self.extra_reward)(o, a, nus)
            with jax.named_scope("constraints"):
                c = violation(o_next if offset is None else o_next + offset, a, nus)
            return (o_next, disc * cfg.gamma), (disc * r, disc * c, a_pol, o)

        o0 = jnp.broadcast_to(obs, (nus.shape[0], obs.shape[-1]))
        xs = (jnp.swapaxes(acts, 0, 1), jnp.swapaxes(noise, 0, 1))
        (o_h, disc), (rs, cs, a_pol, traj) = jax.lax.scan(step, (o0, jnp.ones(())), xs, unroll=self._unroll)
        return rs, cs, a_pol, traj, o_h, disc

    def evaluate(self, params, obs, actions, nu, target=None):
        """(return R, violation C, dreamed observations [H+1, obs]) of one candidate."""
        ret, viol, _, dreams = self.evaluate_batch(params, obs, actions[None], nu[None], *self._no_policy(), target)
        return ret[0], viol[0], dreams[0]

    def _warm_start(self, state: PlanState, target, anchor) -> PlanState:
        cfg = self.cfg
        fresh = PlanState(
            mean=anchor,
            std=jnp.full(anchor.shape, cfg.init_std, jnp.float32),
            cmd_mean=target,
            cmd_std=jnp.full(3, cfg.command_std, jnp.float32),
            started=jnp.ones((), bool),
            predicted=state.predicted,
        )
        if cfg.warm_start == "policy":
            return fresh
        return jax.tree.map(lambda a, b: jnp.where(state.started, a, b), state, fresh)

    def plan(self, params, state: PlanState, obs: jax.Array, target_command: jax.Array, key: jax.Array):
        """One planning step for one robot: obs [obs], target_command [3].

        The action is the optimized plan's first, or with ``act='policy'`` the cloned policy's under the
        optimized command (a reference governor), where the fallback accepts it; else the policy plan's.

        Returns (action [A], command [3], next plan state, info). ``info``: ``dream`` [H+1, obs] of
        the applied plan, ``return`` and ``violation`` of it, ``n_feasible`` (last iteration),
        ``elite_policy_share`` (share of cloned-policy samples among the last elites),
        ``policy_gap`` (||action - pi(o; command)||), ``used_plan`` (False: the policy fallback),
        ``advantage`` (the plan's R - lambda C minus the noise-free policy plan's),
        ``command``, ``mean`` (the optimized action sequence), ``n_searched`` (how many action
        dimensions the search varied), ``departed`` (the applied action differs from the policy
        plan's first; ``used_plan`` is True also for a plan whose actions equal it and whose command
        scores higher) and ``tilted`` (``tilt_gate`` handed the step to the policy).
        """
        cfg = self.cfg
        H, A, M = cfg.horizon, self.action_size, cfg.num_samples
        lo, hi = self.action_bounds
        target = jnp.asarray(target_command, jnp.float32)
        params = self.cast_params(params)
        if self.fns.prepare is not None:
            params = self.fns.prepare(params)
        anchor, anchor_dream = self.policy_rollout(params, obs, target, jnp.zeros((H, A)), dream=True)
        # The policy plan's dreamed peaks of the guarded quantities: the one reference of the tilt guard,
        # in the search (guard_samples) and on the final plan.
        guard_ref = self.guard_peaks(anchor_dream) if cfg.tilt_guard is not None else None
        error = self.prediction_error(state, obs)
        # Its mean square, the command slots aside (0 before the first plan or without an ``obs_size``).
        model_error = jnp.mean(jnp.square(error)) if self.obs_size is not None else jnp.zeros(())
        offset = cfg.constraint_offset * error if cfg.constraint_offset > 0 else None
        was_started = state.started
        state = self._warm_start(state, target, anchor)
        mean0, cmd_mean, cmd_std = state.mean, state.cmd_mean, state.cmd_std
        key, k_iter, k_out = jax.random.split(key, 3)
        # The action search's centre: the policy plan under the target, or (governor_iterations) under
        # the command the governor settles on first, searched through the cloned-policy samples alone.
        centre, centre_dream = anchor, anchor_dream
        if cfg.governor_iterations > 0:
            (_, _, cmd_mean, cmd_std), _ = self._search(
                params, obs, target, anchor, offset, guard_ref, None,
                (state.mean, state.std, cmd_mean, cmd_std), jax.random.split(k_iter, cfg.governor_iterations),
                num_samples=0, num_elites=cfg.governor_elites, free_command=True,
            )  # fmt: skip
            centre, centre_dream = self.policy_rollout(params, obs, cmd_mean, jnp.zeros((H, A)), dream=True)
            # The Gaussian starts on the centre plan, or with 'shift' after t = 0 on the shifted mean.
            mean0 = centre if cfg.warm_start == "policy" else jnp.where(was_started, state.mean, centre)
            k_iter = jax.random.fold_in(k_iter, 1)
        # The search's subspace: the dimensions outside it follow the centre plan.
        searched = self.searched_dimensions(centre_dream if offset is None else centre_dream + offset)
        (mean, std, cmd_mean, cmd_std), stats = self._search(
            params, obs, target, centre, offset, guard_ref, searched,
            (mean0, state.std, cmd_mean, cmd_std), jax.random.split(k_iter, cfg.iterations),
            num_samples=M, num_elites=cfg.num_elites, free_command=cfg.governor_iterations == 0,
        )  # fmt: skip
        # The optimized plan (act='policy': the noise-free policy under nu*) against the noise-free
        # policy plan under the target, in one dream.
        if cfg.act == "policy":
            ret, viol, final, dreams = self.evaluate_batch(
                params,
                obs,
                *self._no_candidates(),
                jnp.stack([cmd_mean, target]),
                jnp.zeros((2, H, A)),
                target,
                anchor,
                offset,
            )
            mean = final[0]
        else:
            both, both_cmds = jnp.stack([mean, anchor]), jnp.stack([cmd_mean, target])
            ret, viol, _, dreams = self.evaluate_batch(
                params, obs, both, both_cmds, *self._no_policy(), target, anchor, offset
            )
        use_plan = jnp.ones((), bool)
        if cfg.fallback_margin >= 0:  # beat the policy on R - lambda C, and violate no more than it
            no_worse = viol[0] <= jnp.maximum(viol[1], cfg.constraint_budget)
            use_plan = no_worse & (ret[0] > ret[1] + cfg.fallback_margin)
        if cfg.feasible_only:  # no plan the model deems safe: the policy acts
            use_plan = use_plan & (viol[0] <= cfg.constraint_budget)
        if cfg.tilt_guard is not None:  # no dreamed peak of a guarded quantity above the policy plan's + margin
            use_plan = use_plan & (self.guard_excess(dreams[:1], guard_ref)[0] <= 0)
        if cfg.model_error_gate > 0:  # plan only where the model has just been right
            use_plan = use_plan & (model_error <= cfg.model_error_gate)
        tilted = jnp.zeros((), bool)
        if cfg.tilt_gate is not None:  # the real robot outside the tilt the plans are held to: the policy acts
            tilted = jnp.any(self.guard(obs) > cfg.tilt_gate)
            use_plan = use_plan & jnp.logical_not(tilted)
        first = mean[0] + std[0] * jax.random.normal(k_out, (A,)) if cfg.sample_output else mean[0]
        # A sampled action, too, stays within the trust region and is the centre plan's outside the subspace.
        first = self.projection(searched, centre[0])(first)
        planned = jnp.clip(first, lo, hi)
        action = jnp.where(use_plan, planned, anchor[0])
        departed = use_plan & jnp.any(planned != jnp.clip(anchor[0], lo, hi))
        command = jnp.where(use_plan, cmd_mean, target)
        pick = lambda x: jnp.where(use_plan, x[0], x[1])  # noqa: E731
        pi_action = jnp.clip(self.fns.policy(params, self.set_command(obs, command)), lo, hi)
        info = {
            "dream": pick(dreams),  # [H+1, obs] of the applied plan
            "return": pick(ret),
            "violation": pick(viol),
            "n_feasible": stats["n_feasible"][-1],
            "elite_policy_share": stats["elite_policy_share"][-1],
            "policy_gap": jnp.linalg.norm(action - pi_action),
            "used_plan": use_plan,
            "advantage": ret[0] - ret[1],  # the plan's model objective over the policy plan's
            "model_error": model_error,  # the last one-step prediction's error on this o_t
            "command": command,
            "mean": mean,
            "n_searched": jnp.asarray(A if searched is None else jnp.sum(searched), jnp.int32),
            "departed": departed,
            "tilted": tilted,  # the tilt gate handed this step to the policy
        }
        # Warm start for the next call ('shift'): shift one step, repeat the last.
        shift = lambda x: jnp.concatenate([x[1:], x[-1:]])  # noqa: E731
        predicted = info["dream"][1] if self.obs_size is not None else state.predicted
        new_state = PlanState(shift(mean), shift(std), cmd_mean, cmd_std, jnp.ones((), bool), predicted)
        return action, command, new_state, info

    def _search(
        self,
        params,
        obs,
        target,
        centre,
        offset,
        guard_ref,
        searched,
        carry,
        keys,
        num_samples,
        num_elites,
        free_command,
    ):
        """The MPPI iterations, one per key, from ``carry`` = (mean, std, cmd_mean, cmd_std) [H, A],
        [H, A], [3], [3]: ``num_samples`` Gaussian action candidates (outside the ``searched`` [A]
        dimensions, if given, the ``centre`` plan's [H, A], which is also the action prior's reference
        and the centre of ``action_trust_region``)
        and the cloned-policy samples, ranked (``num_elites``) and refit. With ``free_command`` the
        commands are sampled around cmd_mean and refit too; otherwise every candidate carries cmd_mean,
        which stays, and the policy samples' noise is confined to the ``searched`` dimensions, so that
        the elites are ranked on the subspace the search varies (under a sampled command the policy
        samples vary everywhere).
        Returns the last carry and per-iteration stats (``n_feasible``, ``elite_policy_share``)."""
        cfg = self.cfg
        H, A, M, P = cfg.horizon, self.action_size, num_samples, cfg.num_policy_samples
        lo, hi = self.action_bounds
        c_lo, c_hi = jnp.asarray(cfg.command_low, jnp.float32), jnp.asarray(cfg.command_high, jnp.float32)
        project = self.projection(searched, centre)

        def iteration(carry, k):
            mean, std, cmd_mean, cmd_std = carry
            k_a, k_c, k_p, k_pc = jax.random.split(k, 4)
            acts = jnp.clip(project(mean + std * jax.random.normal(k_a, (M, H, A))), lo, hi)
            if free_command:
                cmds = jnp.clip(cmd_mean + cmd_std * jax.random.normal(k_c, (M, 3)), c_lo, c_hi)
                p_cmds = jnp.clip(cmd_mean + cmd_std * jax.random.normal(k_pc, (P, 3)), c_lo, c_hi).at[0].set(cmd_mean)
            else:
                cmds, p_cmds = jnp.broadcast_to(cmd_mean, (M, 3)), jnp.broadcast_to(cmd_mean, (P, 3))
            noise = (cfg.policy_noise * jax.random.normal(k_p, (P, H, A))).at[0].set(0.0)
            if searched is not None and not free_command:  # policy samples explore the subspace alone
                noise = jnp.where(searched, noise, 0.0)
            ret, viol, acts, dreams = self.evaluate_batch(
                params, obs, acts, cmds, p_cmds, noise, target, centre, offset
            )
            if cfg.guard_samples:  # a dreamed tilt above the policy plan's counts as a violation
                excess = self.guard_excess(dreams, guard_ref)
                viol, ret = viol + excess, ret - cfg.constraint_weight * excess
            cmds = jnp.concatenate([cmds, p_cmds])
            ret = jnp.where(jnp.isfinite(ret), ret, -1e30)
            viol = jnp.where(jnp.isfinite(viol), viol, 1e30)
            with jax.named_scope("elites"):
                idx, feasible = rank_elites(ret, viol, num_elites, cfg.constraint_budget)
            e_ret, e_acts, e_cmds = ret[idx], acts[idx], cmds[idx]
            scale = cfg.temperature * (jnp.std(e_ret) + 1e-6 * (1.0 + jnp.abs(e_ret[0])))
            w = jax.nn.softmax((e_ret - jnp.max(e_ret)) / scale)
            mu = jnp.einsum("e,eha->ha", w, e_acts)
            sig = jnp.sqrt(jnp.einsum("e,eha->ha", w, jnp.square(e_acts - mu)))
            b = cfg.momentum
            mean = project(b * mu + (1 - b) * mean)
            std = jnp.clip(b * sig + (1 - b) * std, cfg.min_std, cfg.max_std)
            if free_command:
                c_mu = w @ e_cmds
                c_sig = jnp.sqrt(w @ jnp.square(e_cmds - c_mu))
                cmd_mean = jnp.clip(b * c_mu + (1 - b) * cmd_mean, c_lo, c_hi)
                cmd_std = jnp.clip(b * c_sig + (1 - b) * cmd_std, cfg.min_std, cfg.max_std)
            stats = {"n_feasible": jnp.sum(feasible), "elite_policy_share": jnp.mean(idx >= M)}
            return (mean, std, cmd_mean, cmd_std), stats

        return jax.lax.scan(iteration, carry, keys, unroll=keys.shape[0] if cfg.unroll else 1)

    def projection(self, searched: jax.Array | None, centre: jax.Array) -> Callable[[jax.Array], jax.Array]:
        """x -> x within ``action_trust_region`` of ``centre`` (if set) and ``centre``'s outside the
        ``searched`` [A] dimensions (if given): what the search's candidates, its mean and the applied
        action may be."""
        delta = self.cfg.action_trust_region

        def project(x):
            if delta is not None:
                x = jnp.clip(x, centre - delta, centre + delta)
            return x if searched is None else jnp.where(searched, x, centre)

        return project

    def searched_dimensions(self, anchor_dream: jax.Array) -> jax.Array | None:
        """The action dimensions the search varies, [A] bool, or None for all: ``searched_actions``,
        or with ``search_near_limit`` those whose joint comes within that distance of a limit in the
        policy plan's dreamed o_{t+1..t+H} (``anchor_dream`` [H, obs], as the constraints see it)."""
        cfg = self.cfg
        if cfg.search_near_limit is not None:
            return jnp.any(jax.vmap(self.limit_distance)(anchor_dream) < cfg.search_near_limit, 0)
        if cfg.searched_actions is not None:
            return jnp.zeros(self.action_size, bool).at[np.asarray(cfg.searched_actions, int)].set(True)
        return None

    def cast_params(self, params):
        """The model's floating-point parameters in ``compute_dtype`` (unchanged for float32)."""
        if self.cfg.compute_dtype == "float32":
            return params
        dtype = jnp.dtype(self.cfg.compute_dtype)
        return jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, params)

    def _no_policy(self):
        return jnp.zeros((0, 3)), jnp.zeros((0, self.cfg.horizon, self.action_size))

    def _no_candidates(self):
        return jnp.zeros((0, self.cfg.horizon, self.action_size)), jnp.zeros((0, 3))


def export_planner(planner: Planner, params, batch: int | None = None, obs_size: int | None = None) -> bytes:
    """Serialize the jitted planner with ``params`` baked in (jax.export); batch None = one robot.
    ``obs_size``: the planner's own, else the Go1's o_t (`ObsLayout`).

    The exported function works on plain arrays (no piploco types), so the blob runs anywhere jax
    does; `load_exported` wraps it back into the ``plan`` signature.
    """
    from jax import export

    obs_size = obs_size or planner.obs_size or ObsLayout().size

    def flat(mean, std, cmd_mean, cmd_std, started, predicted, obs, cmd, key):
        st = PlanState(mean, std, cmd_mean, cmd_std, started, predicted)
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

    Needs only jax and this module's `PlanState` (or any object with its six fields)."""
    from jax import export

    call = export.deserialize(bytearray(blob)).call

    def run(plan_state, obs, target_command, key):
        p = plan_state
        leaves = (p.mean, p.std, p.cmd_mean, p.cmd_std, p.started, p.predicted)
        action, command, new, info = call(*leaves, obs, target_command, key)
        return action, command, PlanState(*new), info

    return run
