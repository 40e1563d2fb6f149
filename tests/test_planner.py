"""The constrained MPPI planner on problems with known answers, plus its contracts."""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from piploco.config import ConfigError, ModelConfig
from piploco.go1.constants import JOINT_RANGE, NOMINAL_Q
from piploco.go1.obs import ObsLayout
from piploco.internal_model import InternalModel
from piploco.planner import (
    ModelFns,
    Planner,
    PlannerConfig,
    command_bounds,
    export_planner,
    joint_limit_distance,
    joint_position_limits,
    load_exported,
    rank_elites,
    roll_pitch_bounds,
    tilt,
)

from .conftest import fast_jit

A_STAR = jnp.array([1.0, -0.5])
# Linear dynamics (o' = o with the action written into o[3:5]) and a quadratic reward peaked at A_STAR.
QUAD = ModelFns(
    dynamics=lambda p, o, a: o.at[3:5].set(a),
    reward=lambda p, o, a: -jnp.sum(jnp.square(a - A_STAR)),
    value=lambda p, o: jnp.zeros(()),
    policy=lambda p, o: jnp.zeros(2),
)
# The optimizer on its own: no pull towards the (zero) policy plan.
SMALL = dict(horizon=3, iterations=4, num_policy_samples=4, init_std=1.0, sample_output=False, action_prior=0.0)
ident = lambda o, nu: o  # noqa: E731


def _plan(planner, key=0, obs=None):
    obs = jnp.zeros(8) if obs is None else obs
    return fast_jit(planner.plan)(None, planner.init_state(), obs, jnp.zeros(3), jax.random.PRNGKey(key))


def test_first_action_approaches_the_optimum_as_samples_grow():
    errs = []
    for m in (8, 512):
        cfg = PlannerConfig(num_samples=m, num_elites=min(8, m), **SMALL)
        pl = Planner(QUAD, 2, cfg, set_command=ident)
        plan = fast_jit(jax.vmap(pl.plan, in_axes=(None, None, None, None, 0)))  # 8 seeds, one compile
        keys = jax.random.split(jax.random.PRNGKey(0), 8)
        actions = plan(None, pl.init_state(), jnp.zeros(8), jnp.zeros(3), keys)[0]
        errs.append(float(jnp.mean(jnp.linalg.norm(actions - A_STAR, axis=-1))))
    assert errs[1] < errs[0] and errs[1] < 0.1, errs


def test_constraint_excludes_the_unconstrained_optimum():
    cap = lambda o, a, nu: a[0] - 0.5  # a0 <= 0.5 forbids a* = 1  # noqa: E731
    cfg = PlannerConfig(num_samples=512, num_elites=16, **SMALL)
    pl = Planner(QUAD, 2, cfg, constraints=[cap], set_command=ident)
    action, _, _, info = _plan(pl)
    assert float(action[0]) <= 0.5 + 0.03 and float(action[0]) > 0.3
    assert float(action[1]) == pytest.approx(-0.5, abs=0.1)
    assert int(info["n_feasible"]) > 0


def test_all_infeasible_still_finite():
    never = lambda o, a, nu: jnp.ones(()) + jnp.sum(a**2)  # noqa: E731
    cfg = PlannerConfig(num_samples=64, num_elites=8, **SMALL)
    pl = Planner(QUAD, 2, cfg, constraints=[never], set_command=ident)
    action, cmd, state, info = _plan(pl)
    assert int(info["n_feasible"]) == 0
    chex.assert_tree_all_finite((action, cmd, state.mean, state.std, info))
    assert float(jnp.linalg.norm(action)) < 0.5  # least violation pulls the action towards 0


def test_determinism_no_recompile_and_warm_start_shift():
    cfg = PlannerConfig(num_samples=32, num_elites=8, **SMALL)
    pl = Planner(QUAD, 2, cfg, set_command=ident)
    plan = fast_jit(pl.plan)
    s0 = pl.init_state()
    a1, _, s1, info1 = plan(None, s0, jnp.zeros(8), jnp.zeros(3), jax.random.PRNGKey(3))
    a2, _, _, _ = plan(None, s0, jnp.zeros(8), jnp.zeros(3), jax.random.PRNGKey(3))
    np.testing.assert_array_equal(a1, a2)
    a3, _, s2, _ = plan(None, s1, jnp.zeros(8), jnp.zeros(3), jax.random.PRNGKey(4))
    assert plan._cache_size() == 1
    np.testing.assert_allclose(s1.mean[:-1], info1["mean"][1:])
    np.testing.assert_allclose(s1.mean[-1], info1["mean"][-1])
    assert bool(s1.started) and not bool(s0.started)


def test_vmapped_batch_equals_per_robot_calls():
    cfg = PlannerConfig(num_samples=32, num_elites=8, **SMALL)
    pl = Planner(QUAD, 2, cfg, set_command=ident)
    n = 3
    obs = jax.random.normal(jax.random.PRNGKey(0), (n, 8))
    keys = jax.random.split(jax.random.PRNGKey(1), n)
    states = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), pl.init_state())
    acts, _, _, _ = fast_jit(jax.vmap(pl.plan, in_axes=(None, 0, 0, 0, 0)))(None, states, obs, jnp.zeros((n, 3)), keys)
    single = fast_jit(pl.plan)
    for i in range(n):
        a, _, _, _ = single(None, pl.init_state(), obs[i], jnp.zeros(3), keys[i])
        np.testing.assert_allclose(acts[i], a, rtol=1e-4, atol=1e-5)


def test_on_the_nlm_dreamer_with_deployment_constraints_and_export():
    im = InternalModel(ModelConfig(variant="nlm", horizon=2, hidden=(32, 32), estimator_hidden=(16,)), 45, 12)
    params = im.init(jax.random.PRNGKey(0))
    fns = ModelFns(im.dynamics, im.reward, im.value, im.policy)
    layout = ObsLayout()
    cons = [joint_position_limits(layout), roll_pitch_bounds(layout), command_bounds([-1, -1, -1], [1, 1, 1])]
    cfg = PlannerConfig(horizon=4, iterations=2, num_samples=32, num_policy_samples=4, num_elites=8)
    pl = Planner(fns, 12, cfg, constraints=cons, set_command=layout.set_command)
    obs = jnp.zeros(45).at[8].set(-1.0)  # upright: projected gravity z = -1
    target = jnp.array([2.0, 2.0, 0.5])
    action, cmd, state, info = fast_jit(pl.plan)(params, pl.init_state(), obs, target, jax.random.PRNGKey(0))
    assert action.shape == (12,) and cmd.shape == (3,) and info["dream"].shape == (5, 45)
    blob = export_planner(pl, params)
    out = load_exported(blob)(pl.init_state(), obs, target, jax.random.PRNGKey(0))
    np.testing.assert_allclose(out[0], action, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(out[1], cmd, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(out[2].mean, state.mean, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(out[3]["dream"], info["dream"], rtol=1e-5, atol=1e-5)
    # The blob is self-contained: a fresh process with only jax runs it.
    import subprocess
    import sys
    import tempfile

    with tempfile.NamedTemporaryFile(suffix=".bin", delete=False) as f:
        f.write(blob)
    code = (
        "import sys, jax, jax.numpy as jnp; from jax import export;"
        f"call = export.deserialize(bytearray(open({f.name!r}, 'rb').read())).call;"
        "s = (jnp.zeros((4, 12)), jnp.full((4, 12), 0.5), jnp.zeros(3), jnp.full(3, 0.3), jnp.zeros((), bool),"
        " jnp.zeros(0));"
        "a = call(*s, jnp.zeros(45).at[8].set(-1.0), jnp.array([2.0, 2.0, 0.5]), jax.random.PRNGKey(0))[0];"
        "print(a.shape)"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "(12,)" in res.stdout, res.stderr[-500:]


def test_bad_planner_config():
    with pytest.raises(ConfigError, match="num_elites"):
        Planner(QUAD, 2, PlannerConfig(num_samples=4, num_policy_samples=0, num_elites=10))
    with pytest.raises(ConfigError, match="constraint_offset must be >= 0"):
        Planner(QUAD, 2, PlannerConfig(constraint_offset=-1.0), obs_size=8)


def test_unrolled_horizon_gives_the_same_plan():
    cfg = PlannerConfig(horizon=4, iterations=2, num_samples=32, num_policy_samples=4, num_elites=8)
    a = _plan(Planner(QUAD, 2, cfg, set_command=ident))
    b = _plan(Planner(QUAD, 2, dataclasses.replace(cfg, unroll=True), set_command=ident))
    np.testing.assert_allclose(a[0], b[0], rtol=1e-5, atol=1e-6)


def test_batched_dream_equals_per_candidate_evaluation():
    """One scan over M given + P policy candidates = `evaluate` on each, with the policy rolled out."""
    im = InternalModel(ModelConfig(variant="nlm", hidden=(32, 32)), 45, 12)
    params = im.init(jax.random.PRNGKey(0))
    layout = ObsLayout()
    cons = [joint_position_limits(layout), roll_pitch_bounds(layout)]
    cfg = PlannerConfig(horizon=4, num_samples=6, num_policy_samples=3, num_elites=4)
    pl = Planner(ModelFns(im.dynamics, im.reward, im.value, im.policy), 12, cfg, cons, layout.set_command)
    ks = jax.random.split(jax.random.PRNGKey(3), 5)
    obs = 0.3 * jax.random.normal(ks[0], (45,))
    acts = 0.5 * jax.random.normal(ks[1], (6, 4, 12))
    cmds, p_cmds = jax.random.normal(ks[2], (6, 3)), jax.random.normal(ks[3], (3, 3))
    noise = 0.1 * jax.random.normal(ks[4], (3, 4, 12))
    ret, viol, all_acts, dreams = fast_jit(pl.evaluate_batch)(params, obs, acts, cmds, p_cmds, noise)
    p_acts = jax.vmap(pl.policy_rollout, in_axes=(None, None, 0, 0))(params, obs, p_cmds, noise)
    np.testing.assert_allclose(all_acts[6:], p_acts, rtol=1e-5, atol=1e-5)  # bounds (+-10) not reached
    ref = jax.vmap(pl.evaluate, in_axes=(None, None, 0, 0))(
        params, obs, jnp.concatenate([acts, p_acts]), jnp.concatenate([cmds, p_cmds])
    )
    np.testing.assert_allclose(ret, ref[0], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(viol, ref[1], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(dreams, ref[2], rtol=1e-4, atol=1e-5)
    assert float(jnp.max(viol)) > 0  # the comparison covers constraint values, not only zeros


def test_stacked_dynamics_and_reward_heads_plan_as_the_separate_networks_do():
    """`InternalModel.dynamics_reward` on `stack_heads` params (one batched matmul per layer for both
    networks, what `deploy.dreamer_fns` plans with) equals `dynamics` and `reward`, and so does the plan."""
    im = InternalModel(ModelConfig(variant="nlm", hidden=(32, 16)), 45, 12)
    params = jax.tree.map(lambda x: x + 0.05 * jnp.sign(x), im.init(jax.random.PRNGKey(0)))  # nonzero biases
    ks = jax.random.split(jax.random.PRNGKey(1), 2)
    o, a = 0.3 * jax.random.normal(ks[0], (5, 45)), jax.random.normal(ks[1], (5, 12))
    o_next, r = jax.vmap(im.dynamics_reward, in_axes=(None, 0, 0))(im.stack_heads(params), o, a)
    np.testing.assert_allclose(o_next, jax.vmap(im.dynamics, in_axes=(None, 0, 0))(params, o, a), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(r, jax.vmap(im.reward, in_axes=(None, 0, 0))(params, o, a), rtol=1e-5, atol=1e-5)
    assert float(jnp.std(r)) > 1e-3  # the reward column is not the padding
    layout = ObsLayout()
    cfg = PlannerConfig(horizon=4, iterations=2, num_samples=32, num_policy_samples=4, num_elites=8)
    separate = ModelFns(im.dynamics, im.reward, im.value, im.policy)
    stacked = separate._replace(prepare=im.stack_heads, dynamics_reward=im.dynamics_reward)
    obs, target, key = jnp.zeros(45).at[8].set(-1.0), jnp.array([1.0, 0.5, 0.2]), jax.random.PRNGKey(2)
    planners = [Planner(f, 12, cfg, [joint_position_limits(layout)], layout.set_command) for f in (separate, stacked)]
    out = [fast_jit(pl.plan)(params, pl.init_state(), obs, target, key) for pl in planners]
    np.testing.assert_allclose(out[0][0], out[1][0], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(out[0][3]["return"], out[1][3]["return"], rtol=1e-4, atol=1e-4)


# ---- closed loop on toy models with exact dynamics and known answers (issue: planner vs policy) --------
def _closed_loop(planner, params, true_step, obs0, target, steps, seed=0):
    """Plan, apply, step the true dynamics; returns per-step (obs, action, command, info)."""
    target = jnp.asarray(target, jnp.float32)

    def step(carry, key):
        obs, st = carry
        action, command, st, info = planner.plan(params, st, obs, target, key)
        return (true_step(obs, action), st), (obs, action, command, info)

    keys = jax.random.split(jax.random.PRNGKey(seed), steps)
    return fast_jit(lambda: jax.lax.scan(step, (obs0, planner.init_state()), keys)[1])()


def _policy_loop(policy, set_command, true_step, obs0, target, steps):
    def step(obs, _):
        a = policy(None, set_command(obs, target))
        return true_step(obs, a), (obs, a)

    return jax.lax.scan(step, obs0, None, length=steps)[1]


# Velocity lag: o = [nu (3), v (3)], a = desired velocity, v' = v + 0.5 (a - v). The model's reward is
# the tracking of the *substituted* command nu, so nu near the current v scores best: only the
# governor anchors nu at the target.
LAG_W = (1.0, 0.5)
set_nu = lambda o, nu: o.at[:3].set(nu)  # noqa: E731


def _lag_step(o, a):
    return o.at[3:].set(o[3:] + 0.5 * (a - o[3:]))


def _track(nu, v):
    from piploco.rewards import tracking_kernel

    return LAG_W[0] * tracking_kernel(nu[:2], v[:2]) + LAG_W[1] * tracking_kernel(nu[2:], v[2:])


LAG = ModelFns(
    dynamics=lambda p, o, a: _lag_step(o, a),
    reward=lambda p, o, a: _track(o[:3], o[3:]),
    value=lambda p, o: _track(o[:3], o[3:]) / (1 - 0.99),
    policy=lambda p, o: o[:3],
)
TOY = dict(horizon=5, iterations=3, num_samples=128, num_policy_samples=8, num_elites=16)


def test_velocity_lag_keeps_the_command_at_the_target_and_tracks_it():
    target = jnp.array([2.0, 2.0, 0.5])
    pl = Planner(LAG, 3, PlannerConfig(**TOY), set_command=set_nu, tracking_scales=LAG_W)
    obs0 = jnp.zeros(6)
    obs, _, cmds, info = _closed_loop(pl, None, _lag_step, obs0, target, 30)
    assert float(jnp.max(jnp.abs(cmds - target))) <= 0.1
    gamma = 0.99 ** jnp.arange(30)
    true_ret = lambda o: float(jnp.sum(gamma * jax.vmap(_track, (None, 0))(target, o[:, 3:])))  # noqa: E731
    obs_pi, _ = _policy_loop(LAG.policy, set_nu, _lag_step, obs0, target, 30)
    assert true_ret(obs) >= 0.95 * true_ret(obs_pi), (true_ret(obs), true_ret(obs_pi))
    # Without the governor (the paper's objective), nu drifts to what is easy to track.
    free = Planner(LAG, 3, PlannerConfig(**TOY, fallback_margin=-1.0), set_command=set_nu)
    _, _, cmds_free, _ = _closed_loop(free, None, _lag_step, obs0, target, 30)
    assert float(jnp.max(jnp.abs(cmds_free - target))) > 0.1


def test_rate_limited_controller_ramps_the_target_from_rest():
    from piploco.deploy import Controller, rate_limited

    echo = Controller(lambda n: jnp.zeros(()), lambda c, obs, target, key: (target, target, c, {}))
    ctrl = rate_limited(echo, 0.5)
    carry, target, seen = ctrl.init(2), jnp.array([[2.0, -1.0, 0.2], [0.0, 0.0, 0.0]]), []
    for _ in range(5):
        _, cmd, carry, _ = ctrl.act(carry, None, target, None)
        seen.append(cmd)
    np.testing.assert_allclose(
        np.stack(seen)[:, 0], [[0.5, -0.5, 0.2], [1, -1, 0.2], [1.5, -1, 0.2], [2, -1, 0.2], [2, -1, 0.2]]
    )
    np.testing.assert_allclose(np.stack(seen)[:, 1], 0.0)


FLAT = ModelFns(
    dynamics=lambda p, o, a: o,
    reward=lambda p, o, a: jnp.zeros(()),
    value=lambda p, o: jnp.zeros(()),
    policy=lambda p, o: jnp.zeros(3),
)


@pytest.mark.parametrize("warm_start", ["policy", "shift"])
def test_flat_objective_leaves_the_extreme_command_unchanged(warm_start):
    target = jnp.array([2.0, 2.0, 0.5])
    cfg = PlannerConfig(**TOY, warm_start=warm_start, command_low=(-2.5, -2.5, -1.0), command_high=(2.5, 2.5, 1.0))
    cfg.check_target(target)
    for fallback in (0.0, -1.0):
        pl = Planner(
            FLAT, 3, dataclasses.replace(cfg, fallback_margin=fallback), set_command=set_nu, tracking_scales=LAG_W
        )
        _, _, cmds, info = _closed_loop(pl, None, lambda o, a: o, jnp.zeros(6), target, 50)
        err = jnp.max(jnp.abs(cmds - target), -1)
        if fallback >= 0:  # nothing beats the policy plan under the target: the target itself
            np.testing.assert_allclose(np.asarray(cmds)[[0, -1]], np.stack([target, target]), atol=1e-6)
            assert not bool(jnp.any(info["used_plan"]))
        else:  # the optimized command, without drift over 50 calls
            assert float(err[0]) < 0.05 and float(err[-1]) < 0.05 and float(jnp.max(err)) < 0.05


def test_target_on_a_command_bound_is_refused():
    with pytest.raises(ConfigError, match="strictly inside"):
        PlannerConfig(command_low=(-2, -2, -1), command_high=(2, 2, 1)).check_target([2.0, 2.0, 0.5])
    with pytest.raises(ConfigError, match="command_low"):
        PlannerConfig(command_low=(0, 0, 0), command_high=(0, 1, 1)).validate()


def test_all_infeasible_elites_are_exactly_the_least_violating():
    # Violations far below 1e12: the old key -1e20 - C rounded them all to -1e20 (ties -> rows 0..k-1).
    key = jax.random.PRNGKey(0)
    viol = 1e-3 + jax.random.uniform(key, (530,))
    ret = jax.random.normal(jax.random.PRNGKey(1), (530,))
    idx, feasible = rank_elites(ret, viol, 60, 0.0)
    assert not bool(jnp.any(feasible))
    np.testing.assert_array_equal(np.asarray(idx), np.argsort(np.asarray(viol))[:60])
    # Mixed: the feasible by return first, then the infeasible by violation.
    viol = viol.at[jnp.arange(0, 530, 20)].set(0.0)  # 27 feasible
    idx, feasible = rank_elites(ret, viol, 60, 0.0)
    f = np.flatnonzero(np.asarray(feasible))
    expect_f = f[np.argsort(-np.asarray(ret)[f])]
    inf = np.flatnonzero(~np.asarray(feasible))
    expect_i = inf[np.argsort(np.asarray(viol)[inf])][: 60 - len(f)]
    np.testing.assert_array_equal(np.asarray(idx), np.concatenate([expect_f, expect_i]))


def test_infeasible_now_but_recoverable_finds_feasible_plans():
    """Constraints apply to the predicted o_{t+1..t+H}: a current state outside a bound that the
    actions can leave does not make every sample infeasible (it did when o_t was constrained)."""
    bound = lambda o, a, nu: o[3] - 1.2  # o[3] <= 1.2; the dynamics write a into o[3:5]  # noqa: E731
    cfg = PlannerConfig(num_samples=64, num_elites=8, **SMALL)
    pl = Planner(QUAD, 2, cfg, constraints=[bound], set_command=ident)
    obs = jnp.zeros(8).at[3].set(2.0)  # violating now
    action, _, _, info = _plan(pl, obs=obs)
    assert int(info["n_feasible"]) > 0
    assert float(info["violation"]) == 0.0 and float(action[0]) <= 1.2


# A limit-cycle "gait": x rotates by 0.3 rad a step, the action pushes it; the policy pulls the radius to 1.
ROT = jnp.array([[np.cos(0.3), -np.sin(0.3)], [np.sin(0.3), np.cos(0.3)]])


def _cycle_step(o, a):
    return o.at[3:5].set(ROT @ o[3:5] + a)


def _cycle_policy(p, o):
    y = ROT @ o[3:5]
    r = jnp.linalg.norm(y) + 1e-6
    return -0.5 * (r - 1.0) * y / r


def _cycle_reward(o, a):
    return jnp.exp(-jnp.square(jnp.linalg.norm(o[3:5]) - 1.0) / 0.1) - 0.1 * jnp.sum(jnp.square(a))


def _cycle_fns(value_noise: float) -> ModelFns:
    def value(p, o):
        v = jnp.exp(-jnp.square(jnp.linalg.norm(o[3:5]) - 1.0) / 0.1) / (1 - 0.99)
        return v + value_noise / (1 - 0.99) * jnp.sin(17.0 * o[3]) * jnp.cos(13.0 * o[4])

    return ModelFns(lambda p, o, a: _cycle_step(o, a), lambda p, o, a: _cycle_reward(o, a), value, _cycle_policy)


@pytest.mark.parametrize("value_noise, ratio", [(0.0, 0.98), (0.1, 0.9)])
def test_limit_cycle_gait_planner_return_is_close_to_the_policy(value_noise, ratio):
    pl = Planner(_cycle_fns(value_noise), 2, PlannerConfig(**TOY), set_command=ident)
    obs0 = jnp.zeros(8).at[3].set(1.6)
    steps, gamma = 40, 0.99 ** jnp.arange(40)
    obs, act, _, _ = _closed_loop(pl, None, _cycle_step, obs0, jnp.zeros(3), steps)
    obs_pi, act_pi = _policy_loop(_cycle_policy, ident, _cycle_step, obs0, jnp.zeros(3), steps)
    ret = float(jnp.sum(gamma * jax.vmap(_cycle_reward)(obs, act)))
    ret_pi = float(jnp.sum(gamma * jax.vmap(_cycle_reward)(obs_pi, act_pi)))
    assert ret_pi > 10 and ret >= ratio * ret_pi, (ret, ret_pi)


def test_diagnostics_in_info():
    target = jnp.array([1.0, 0.0, 0.0])
    pl = Planner(LAG, 3, PlannerConfig(**TOY), set_command=set_nu, tracking_scales=LAG_W)
    _, _, _, info = fast_jit(pl.plan)(None, pl.init_state(), jnp.zeros(6), target, jax.random.PRNGKey(0))
    for k in ("n_feasible", "elite_policy_share", "policy_gap", "command", "used_plan"):
        assert k in info and np.all(np.isfinite(np.asarray(info[k], np.float32)))
    assert 0.0 <= float(info["elite_policy_share"]) <= 1.0 and int(info["n_feasible"]) == 128 + 8


def test_model_error_gate_falls_back_where_the_model_was_just_wrong():
    cfg = PlannerConfig(num_samples=256, num_elites=16, model_error_gate=0.5, **SMALL)
    with pytest.raises(ConfigError, match="obs_size"):
        Planner(QUAD, 2, cfg, set_command=ident)
    pl = Planner(QUAD, 2, cfg, set_command=ident, obs_size=8)
    plan = fast_jit(pl.plan)
    key = jax.random.PRNGKey(0)
    action, _, state, info = plan(None, pl.init_state(), jnp.zeros(8), jnp.zeros(3), key)
    assert bool(info["used_plan"]) and float(info["model_error"]) == 0.0  # nothing predicted yet
    np.testing.assert_allclose(state.predicted[3:5], action, atol=1e-6)  # the dreamed o_{t+1}
    # The world did what the model said: plan again.
    _, _, _, info = plan(None, state, state.predicted, jnp.zeros(3), key)
    assert bool(info["used_plan"]) and float(info["model_error"]) < 1e-10
    # It did not: the policy acts (its action is 0 here), and the error is reported.
    surprise = state.predicted.at[3:5].add(3.0)
    action, _, _, info = plan(None, state, surprise, jnp.zeros(3), key)
    assert not bool(info["used_plan"]) and float(info["model_error"]) == pytest.approx(18 / 8, rel=1e-5)
    np.testing.assert_array_equal(np.asarray(action), 0.0)


def test_feasible_only_applies_the_policy_where_no_plan_is_safe():
    cap = lambda o, a, nu: a[0] - 0.5  # a0 <= 0.5: feasible plans exist  # noqa: E731
    never = lambda o, a, nu: jnp.ones(()) + jnp.sum(a**2)  # noqa: E731
    cfg = PlannerConfig(num_samples=256, num_elites=16, feasible_only=True, fallback_margin=-1.0, **SMALL)
    action, _, _, info = _plan(Planner(QUAD, 2, cfg, constraints=[cap], set_command=ident))
    assert bool(info["used_plan"]) and 0.3 < float(action[0]) <= 0.53  # a safe plan is applied
    action, cmd, _, info = _plan(Planner(QUAD, 2, cfg, constraints=[never], set_command=ident))
    assert not bool(info["used_plan"]) and float(info["violation"]) > 0
    np.testing.assert_array_equal(np.asarray(action), 0.0)  # the (zero) policy action and the target
    np.testing.assert_array_equal(np.asarray(cmd), 0.0)
    off = dataclasses.replace(cfg, feasible_only=False)
    _, _, _, info = _plan(Planner(QUAD, 2, off, constraints=[never], set_command=ident))
    assert bool(info["used_plan"])  # without it the least-violating plan is applied


def test_constraint_offset_tightens_the_bounds_by_the_last_prediction_error():
    cap = lambda o, a, nu: o[3] - 0.5  # the dreamed state o[3] (the action written there) <= 0.5  # noqa: E731
    cfg = PlannerConfig(num_samples=512, num_elites=16, constraint_offset=1.0, **SMALL)
    with pytest.raises(ConfigError, match="obs_size"):
        Planner(QUAD, 2, cfg, constraints=[cap], set_command=ident)
    pl = Planner(QUAD, 2, cfg, constraints=[cap], set_command=ident, obs_size=8)
    plan = fast_jit(pl.plan)
    key = jax.random.PRNGKey(0)
    action, _, state, _ = plan(None, pl.init_state(), jnp.zeros(8), jnp.zeros(3), key)
    assert 0.35 < float(action[0]) <= 0.53  # nothing predicted yet: the plain bound
    # The world ran 0.3 ahead of the dream in o[3]: the bound binds 0.3 earlier (a0 <= 0.2).
    action, _, _, info = plan(None, state, state.predicted.at[3].add(0.3), jnp.zeros(3), key)
    assert 0.05 < float(action[0]) <= 0.23 and int(info["n_feasible"]) > 0
    off = Planner(QUAD, 2, dataclasses.replace(cfg, constraint_offset=0.0), constraints=[cap], set_command=ident)
    action, _, _, _ = fast_jit(off.plan)(None, state, state.predicted.at[3].add(0.3), jnp.zeros(3), key)
    assert float(action[0]) > 0.35  # without it the dream alone decides


def test_tilt_guard_applies_only_plans_that_dream_no_higher_peak_than_the_policy_plus_the_margin():
    """QUAD's plan writes a* = (1, -0.5) into o[3:5]; the zero policy plan writes 0 there."""
    cfg = PlannerConfig(num_samples=256, num_elites=16, tilt_guard=0.0, **SMALL)
    with pytest.raises(ConfigError, match="guard"):
        Planner(QUAD, 2, cfg, set_command=ident)
    guard = lambda o: jnp.abs(o[3:4])  # noqa: E731
    action, cmd, _, info = _plan(Planner(QUAD, 2, cfg, set_command=ident, guard=guard))
    assert not bool(info["used_plan"])  # the plan's dreamed peak ~1 > the policy's 0: the policy acts
    np.testing.assert_array_equal(np.asarray(action), 0.0)
    np.testing.assert_array_equal(np.asarray(cmd), 0.0)
    loose = Planner(QUAD, 2, dataclasses.replace(cfg, tilt_guard=1.5), set_command=ident, guard=guard)
    action, _, _, info = _plan(loose)
    assert bool(info["used_plan"]) and float(action[0]) > 0.8  # within the margin: the plan acts
    # Ranked by the guard, the search keeps |a0| <= 0.5 (the policy's 0 plus the margin): the
    # constrained optimum (0.5, -0.5), which the final guard accepts.
    searched = Planner(
        QUAD, 2, dataclasses.replace(cfg, tilt_guard=0.5, guard_samples=True), set_command=ident, guard=guard
    )
    action, _, _, info = _plan(searched)
    assert bool(info["used_plan"]) and 0.35 < float(action[0]) <= 0.5 and float(action[1]) < -0.1
    gated = Planner(QUAD, 2, dataclasses.replace(cfg, tilt_guard=0.5), set_command=ident, guard=guard)
    assert not bool(_plan(gated)[3]["used_plan"])  # searched without it, the plan (a0 ~ 1) is rejected
    with pytest.raises(ConfigError, match="guard_samples"):
        PlannerConfig(guard_samples=True).validate()
    # A negative margin asks for a lower dreamed peak than the policy plan's: guarding |o[3] - 0.8|, the
    # policy plan's peak is 0.8. At -0.5 the optimum a0 = 1 (peak 0.2) passes; at -0.7 the peak must
    # be <= 0.1, so the guarded search finds a0 near 0.9, and the unguarded search's a0 ~ 1 is rejected.
    lower = lambda o: jnp.abs(o[3:4] - 0.8)  # noqa: E731
    below = lambda g, gs: Planner(  # noqa: E731
        QUAD, 2, dataclasses.replace(cfg, tilt_guard=g, guard_samples=gs), set_command=ident, guard=lower
    )
    action, _, _, info = _plan(below(-0.5, False))
    assert bool(info["used_plan"]) and float(action[0]) > 0.8
    action, _, _, info = _plan(below(-0.7, True))
    assert bool(info["used_plan"]) and 0.7 <= float(action[0]) <= 0.9
    assert not bool(_plan(below(-0.7, False))[3]["used_plan"])
    untouched = Planner(QUAD, 2, cfg, set_command=ident, guard=lambda o: jnp.abs(o[5:6]))
    assert bool(_plan(untouched)[3]["used_plan"])  # a quantity the plan does not raise
    # The Go1 guard: abs roll and pitch from the projected gravity.
    layout = ObsLayout()
    o = jnp.zeros(layout.size).at[layout.gravity].set(jnp.array([-np.sin(0.2), np.sin(0.1), -1.0]))
    np.testing.assert_allclose(tilt(layout)(o), [np.arctan(np.sin(0.1)), np.arctan(np.sin(0.2))], rtol=1e-5)


def test_tilt_gate_hands_a_robot_tilted_beyond_it_to_the_policy_under_the_target():
    """The gate reads the observed o_t, not a dream: with guard |o[6]|, a robot at o[6] = 0.5 is past a
    0.4 gate, so the policy's action (0) and the target act, while the same plan acts at o[6] = 0.3
    (QUAD's plan moves only o[3:5], so the dreams alone never trip it)."""
    cfg = PlannerConfig(num_samples=256, num_elites=16, tilt_gate=0.4, **SMALL)
    with pytest.raises(ConfigError, match="guard"):
        Planner(QUAD, 2, cfg, set_command=ident)
    pl = Planner(QUAD, 2, cfg, set_command=ident, guard=lambda o: jnp.abs(o[6:7]))
    action, cmd, _, info = _plan(pl, obs=jnp.zeros(8).at[6].set(-0.3))
    assert bool(info["used_plan"]) and not bool(info["tilted"]) and float(action[0]) > 0.8
    action, cmd, _, info = _plan(pl, obs=jnp.zeros(8).at[6].set(-0.5))
    assert not bool(info["used_plan"]) and bool(info["tilted"])
    np.testing.assert_array_equal(np.asarray(action), 0.0)
    np.testing.assert_array_equal(np.asarray(cmd), 0.0)
    for bad in (0.0, -0.1, float("nan")):
        with pytest.raises(ConfigError, match="tilt_gate"):
            PlannerConfig(tilt_gate=bad).validate()


def test_searched_actions_vary_only_those_dimensions_and_the_rest_follow_the_policy_plan():
    """QUAD's optimum is a* = (1, -0.5); the policy plays (0.2, 0.3). Searching only dimension 0, the
    plan is (1, 0.3) at every step: the constrained optimum, with dimension 1 exactly the policy's."""
    fns = QUAD._replace(policy=lambda p, o: jnp.array([0.2, 0.3]))
    cfg = PlannerConfig(num_samples=256, num_elites=16, searched_actions=(0,), **SMALL)
    action, _, _, info = _plan(Planner(fns, 2, cfg, set_command=ident))
    assert bool(info["used_plan"]) and float(action[0]) == pytest.approx(1.0, abs=0.1)
    np.testing.assert_array_equal(np.asarray(info["mean"][:, 1]), np.float32(0.3))
    assert float(_plan(Planner(fns, 2, dataclasses.replace(cfg, searched_actions=None), set_command=ident))[0][1]) < 0
    sampled = _plan(Planner(fns, 2, dataclasses.replace(cfg, sample_output=True), set_command=ident))[0]
    assert float(sampled[1]) == np.float32(0.3)
    for bad in ((2,), (0, 0), (), (-1,)):
        with pytest.raises(ConfigError, match="searched_actions"):
            Planner(fns, 2, dataclasses.replace(cfg, searched_actions=bad), set_command=ident)


def test_action_trust_region_bounds_the_plan_around_the_policy_plan():
    """QUAD's optimum a* = (1, -0.5), the policy plays (0.2, 0.3): within 0.3 of the policy plan the
    constrained optimum is (0.5, 0.0), at every step, a sampled action included; with dimension 0 alone
    searched it is (0.5, 0.3)."""
    fns = QUAD._replace(policy=lambda p, o: jnp.array([0.2, 0.3]))
    cfg = PlannerConfig(num_samples=256, num_elites=16, action_trust_region=0.3, **SMALL)
    action, _, _, info = _plan(Planner(fns, 2, cfg, set_command=ident))
    assert bool(info["used_plan"])
    np.testing.assert_allclose(np.asarray(action), [0.5, 0.0], atol=0.02)
    mean = np.asarray(info["mean"])
    assert np.all(np.abs(mean - np.float32([0.2, 0.3])) <= 0.3 + 1e-6)
    np.testing.assert_allclose(mean, np.broadcast_to([0.5, 0.0], mean.shape), atol=0.05)
    sampled = _plan(Planner(fns, 2, dataclasses.replace(cfg, sample_output=True, min_std=1.0), set_command=ident))[0]
    assert np.all(np.abs(np.asarray(sampled) - np.float32([0.2, 0.3])) <= 0.3 + 1e-6)
    action = _plan(Planner(fns, 2, dataclasses.replace(cfg, searched_actions=(0,)), set_command=ident))[0]
    np.testing.assert_allclose(np.asarray(action), [0.5, 0.3], atol=0.02)
    for bad in (0.0, -0.1, float("inf")):
        with pytest.raises(ConfigError, match="action_trust_region"):
            Planner(fns, 2, dataclasses.replace(cfg, action_trust_region=bad), set_command=ident)


def test_search_near_limit_varies_only_the_joints_the_policy_plan_brings_near_a_limit():
    """QUAD with limits at 1 on both dimensions (o[3:5] holds the last action); the policy plays
    (0.2, 0.3), so its dream comes within 0.8 and 0.7 of them. Within 0.75 only dimension 1 is
    searched (the plan is (0.2, -0.5)); within 0.5 none is (the policy's action exactly); within 0.9
    both are (the optimum (1, -0.5))."""
    fns = QUAD._replace(policy=lambda p, o: jnp.array([0.2, 0.3]))
    dist = lambda o: 1.0 - o[3:5]  # noqa: E731
    cfg = PlannerConfig(num_samples=256, num_elites=16, search_near_limit=0.75, **SMALL)
    action, _, _, info = _plan(Planner(fns, 2, cfg, set_command=ident, limit_distance=dist))
    assert int(info["n_searched"]) == 1 and bool(info["used_plan"]) and bool(info["departed"])
    assert float(action[1]) == pytest.approx(-0.5, abs=0.1)
    np.testing.assert_array_equal(np.asarray(info["mean"][:, 0]), np.float32(0.2))
    planner = Planner(fns, 2, dataclasses.replace(cfg, search_near_limit=0.5), set_command=ident, limit_distance=dist)
    action, _, _, info = _plan(planner)
    assert int(info["n_searched"]) == 0 and not bool(info["departed"])  # the policy's own action
    np.testing.assert_array_equal(np.asarray(action), np.float32([0.2, 0.3]))
    planner = Planner(fns, 2, dataclasses.replace(cfg, search_near_limit=0.9), set_command=ident, limit_distance=dist)
    action, _, _, info = _plan(planner)
    assert int(info["n_searched"]) == 2
    np.testing.assert_allclose(np.asarray(action), [1.0, -0.5], atol=0.1)
    with pytest.raises(ConfigError, match="limit_distance"):
        Planner(fns, 2, cfg, set_command=ident)
    for bad in (dict(search_near_limit=0.0), dict(search_near_limit=float("nan")), dict(searched_actions=(0,))):
        with pytest.raises(ConfigError, match="search_near_limit"):
            Planner(fns, 2, dataclasses.replace(cfg, **bad), set_command=ident, limit_distance=dist)


def test_joint_limit_distance_is_the_distance_to_the_nearer_go1_limit():
    """Joints 0.05 above the lower limit, joint 1 0.02 below the upper, joint 2 0.1 past it; and
    everywhere the joint-limit constraint's margin minus its value."""
    layout = ObsLayout()
    q = jnp.asarray(JOINT_RANGE[:, 0] + 0.05).at[1].set(JOINT_RANGE[1, 1] - 0.02).at[2].set(JOINT_RANGE[2, 1] + 0.1)
    o = jnp.zeros(layout.size).at[layout.dof_pos].set((q - jnp.asarray(NOMINAL_Q)) * layout.scale("dof_pos"))
    distance = joint_limit_distance(layout)
    np.testing.assert_allclose(distance(o)[:4], [0.05, 0.02, -0.1, 0.05], atol=1e-5)
    o = 0.5 * jax.random.normal(jax.random.PRNGKey(0), (layout.size,))
    np.testing.assert_allclose(distance(o), 0.1 - joint_position_limits(layout, 0.1)(o, None, None), atol=1e-5)


# A policy that asks for its command (a = nu) and a model whose reward prefers a comfortable command
# COMFORT: for the policy held at nu the objective is -EFFORT sum_k gamma^k |nu - COMFORT|^2 plus the
# governor, so the best command lies between the two, where a grid search over nu finds it.
EFFORT, COMFORT = 40.0, jnp.array([1.0, 1.0, 0.25])
GAIN_MIN, GAIN_MEAN = 0.6, 0.85  # seeds 0-9 gave 0.78-0.91 and 0.90-0.96
GOVERN = ModelFns(
    dynamics=lambda p, o, a: _lag_step(o, a),
    reward=lambda p, o, a: -EFFORT * jnp.sum(jnp.square(a - COMFORT)),
    value=lambda p, o: jnp.zeros(()),
    policy=lambda p, o: o[:3],
)


def test_act_policy_applies_the_policy_under_the_command_that_maximizes_the_objective():
    from piploco.rewards import tracking_kernel

    target = jnp.array([1.5, 1.5, 0.5])
    cfg = PlannerConfig(
        horizon=5, iterations=8, num_samples=0, num_policy_samples=128, num_elites=16, action_prior=0.0, act="policy"
    )
    pl = Planner(GOVERN, 3, cfg, set_command=set_nu, tracking_scales=LAG_W)
    obs0 = jnp.zeros(6)
    _, actions, cmds, info = _closed_loop(pl, None, _lag_step, obs0, target, 8)
    # What acts is the policy under the optimized command, exactly.
    np.testing.assert_array_equal(np.asarray(actions), np.asarray(cmds))
    assert bool(jnp.all(info["used_plan"])) and float(jnp.max(info["policy_gap"])) == 0.0
    # The command is the objective's maximizer, J(nu) for the policy held at nu: by symmetry the best
    # is nu = (s, s, z), with s and z found on a grid. A sampler restarted at the target every call
    # stops short of it, so the test asks for most of the gain J(best) - J(target) on every call.
    disc = float(np.sum(0.99 ** np.arange(5)))

    def J(nu):
        nu = jnp.atleast_2d(nu)
        gov = LAG_W[0] * tracking_kernel(nu[:, :2], target[:2]) + LAG_W[1] * tracking_kernel(nu[:, 2:], target[2:])
        return np.asarray(-EFFORT * disc * jnp.sum(jnp.square(nu - COMFORT), -1) + gov / 0.01)

    s, z = np.meshgrid(np.linspace(0.5, 1.6, 1101), np.linspace(0.0, 0.6, 601), indexing="ij")
    grid = np.stack([s.ravel(), s.ravel(), z.ravel()], -1)
    best = grid[np.argmax(J(grid))]
    assert best[0] < 1.4 and best[2] < 0.45  # the reward pulls the best command well short of the target
    gain = (J(cmds) - J(target)) / (J(best) - J(target))
    assert float(gain.min()) > GAIN_MIN and float(gain.mean()) > GAIN_MEAN, gain
    # A flat objective: nothing beats the policy under the target, so it acts with the target.
    flat = Planner(FLAT, 3, cfg, set_command=set_nu, tracking_scales=LAG_W)
    _, actions, cmds, info = _closed_loop(flat, None, lambda o, a: o, obs0, target, 3)
    np.testing.assert_array_equal(np.asarray(cmds), np.broadcast_to(target, cmds.shape))
    assert not bool(jnp.any(info["used_plan"])) and not bool(jnp.any(info["departed"]))
    for bad, match in (
        (dict(act="plans"), "planner.act"),
        (dict(act="policy", num_samples=0, num_policy_samples=0, num_elites=4), "num_policy_samples >= 1"),
        (dict(act="policy", num_samples=4, num_elites=4), "num_samples must be 0"),
        (dict(act="policy", num_samples=0, search_near_limit=0.1), "do not apply"),
        (dict(act="plan", num_samples=0), "must be >= 1"),
    ):
        with pytest.raises(ConfigError, match=match):
            PlannerConfig(**bad).validate()


def test_governor_iterations_search_the_joints_around_the_policy_under_the_governed_command():
    """governor_iterations: the command first (the governor of act='policy', same samples), then the
    action search on dimension 2 around pi(o; nu*). The unsearched dimensions are the governor's action,
    and the searched one moves to the reward's optimum COMFORT[2], which the policy never reaches."""
    target = jnp.array([1.5, 1.5, 0.5])
    common = dict(horizon=5, iterations=8, num_policy_samples=128, num_elites=16, action_prior=0.0)
    governor = Planner(
        GOVERN, 3, PlannerConfig(num_samples=0, act="policy", **common), set_command=set_nu, tracking_scales=LAG_W
    )
    cfg = PlannerConfig(num_samples=256, governor_iterations=8, governor_elites=16, searched_actions=(2,), **common)
    hybrid = Planner(GOVERN, 3, cfg, set_command=set_nu, tracking_scales=LAG_W)
    obs0 = jnp.zeros(6)
    _, a_gov, nu_gov, _ = _closed_loop(governor, None, _lag_step, obs0, target, 6)
    _, a_hyb, nu_hyb, info = _closed_loop(hybrid, None, _lag_step, obs0, target, 6)
    # The objective does not depend on the state, so with the same keys the governed command is the same.
    np.testing.assert_allclose(np.asarray(nu_hyb), np.asarray(nu_gov), atol=1e-5)
    assert float(jnp.min(target[:2] - nu_gov[:, :2])) > 0.05  # the governor did lower the command
    np.testing.assert_allclose(np.asarray(a_hyb[:, :2]), np.asarray(a_gov[:, :2]), atol=1e-5)
    assert bool(jnp.all(info["used_plan"])) and bool(jnp.all(info["n_searched"] == 1))
    assert float(jnp.min(a_gov[:, 2] - COMFORT[2])) > 0.05  # pi(o; nu*) stops short of the reward's optimum
    np.testing.assert_allclose(np.asarray(a_hyb[:, 2]), float(COMFORT[2]), atol=0.03)
    # The whole optimized sequence's unsearched dimensions are the policy plan's under nu*: a = nu*.
    mean = np.asarray(info["mean"])  # [steps, H, A]
    np.testing.assert_allclose(
        mean[:, :, :2], np.broadcast_to(np.asarray(nu_hyb)[:, None, :2], mean[:, :, :2].shape), atol=1e-5
    )
    with pytest.raises(ConfigError, match="governor_iterations"):
        PlannerConfig(act="policy", num_samples=0, governor_iterations=2, num_elites=4).validate()
    with pytest.raises(ConfigError, match="num_policy_samples must be >= 1"):
        PlannerConfig(num_policy_samples=0, governor_iterations=2).validate()
    with pytest.raises(ConfigError, match="governor_iterations must be >= 0"):
        PlannerConfig(governor_iterations=-1).validate()
    with pytest.raises(ConfigError, match="governor_elites must be in 1..num_policy_samples"):
        PlannerConfig(governor_iterations=2, governor_elites=31).validate()
