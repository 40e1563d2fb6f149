"""The constrained MPPI planner on problems with known answers, plus its contracts."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from piploco.config import ConfigError, ModelConfig
from piploco.internal_model import InternalModel
from piploco.planner import (
    ModelFns,
    ObsLayout,
    Planner,
    PlannerConfig,
    command_bounds,
    export_planner,
    joint_position_limits,
    load_exported,
    roll_pitch_bounds,
)

A_STAR = jnp.array([1.0, -0.5])
# Linear dynamics (o' = o with the action written into o[3:5]) and a quadratic reward peaked at A_STAR.
QUAD = ModelFns(
    dynamics=lambda p, o, a: o.at[3:5].set(a),
    reward=lambda p, o, a: -jnp.sum(jnp.square(a - A_STAR)),
    value=lambda p, o: jnp.zeros(()),
    policy=lambda p, o: jnp.zeros(2),
)
SMALL = dict(horizon=3, iterations=4, num_policy_samples=4, init_std=1.0, sample_output=False)
ident = lambda o, nu: o  # noqa: E731


def _plan(planner, key=0, obs=None):
    obs = jnp.zeros(8) if obs is None else obs
    return jax.jit(planner.plan)(None, planner.init_state(), obs, jnp.zeros(3), jax.random.PRNGKey(key))


def test_first_action_approaches_the_optimum_as_samples_grow():
    errs = []
    for m in (8, 64, 512):
        cfg = PlannerConfig(num_samples=m, num_elites=min(8, m), **SMALL)
        pl = Planner(QUAD, 2, cfg, set_command=ident)
        e = [float(jnp.linalg.norm(_plan(pl, k)[0] - A_STAR)) for k in range(4)]
        errs.append(np.mean(e))
    assert errs[2] < errs[0] and errs[2] < 0.1, errs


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
    for x in jax.tree.leaves((action, cmd, state, info)):
        assert np.all(np.isfinite(np.asarray(x)))
    assert float(jnp.linalg.norm(action)) < 0.5  # least violation pulls the action towards 0


def test_determinism_no_recompile_and_warm_start_shift():
    cfg = PlannerConfig(num_samples=32, num_elites=8, **SMALL)
    pl = Planner(QUAD, 2, cfg, set_command=ident)
    plan = jax.jit(pl.plan)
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
    acts, _, _, _ = jax.jit(jax.vmap(pl.plan, in_axes=(None, 0, 0, 0, 0)))(None, states, obs, jnp.zeros((n, 3)), keys)
    single = jax.jit(pl.plan)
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
    action, cmd, state, info = jax.jit(pl.plan)(params, pl.init_state(), obs, target, jax.random.PRNGKey(0))
    assert action.shape == (12,) and cmd.shape == (3,) and info["dream"].shape == (5, 45)
    blob = export_planner(pl, params)
    out = load_exported(blob)(pl.init_state(), obs, target, jax.random.PRNGKey(0))
    np.testing.assert_allclose(out[0], action, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out[1], cmd, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out[2].mean, state.mean, rtol=1e-5, atol=1e-6)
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
        "s = (jnp.zeros((4, 12)), jnp.full((4, 12), 0.5), jnp.zeros(3), jnp.full(3, 0.3), jnp.zeros((), bool));"
        "a = call(*s, jnp.zeros(45).at[8].set(-1.0), jnp.array([2.0, 2.0, 0.5]), jax.random.PRNGKey(0))[0];"
        "print(a.shape)"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "(12,)" in res.stdout, res.stderr[-500:]


def test_bad_planner_config():
    with pytest.raises(ConfigError, match="num_elites"):
        Planner(QUAD, 2, PlannerConfig(num_samples=4, num_policy_samples=0, num_elites=10))


def test_unrolled_horizon_gives_the_same_plan():
    import dataclasses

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
    ret, viol, all_acts = jax.jit(pl.evaluate_batch)(params, obs, acts, cmds, p_cmds, noise)
    p_acts = jax.vmap(pl.policy_rollout, in_axes=(None, None, 0, 0))(params, obs, p_cmds, noise)
    np.testing.assert_allclose(all_acts[6:], p_acts, rtol=1e-5, atol=1e-5)  # bounds (+-10) not reached
    ref = jax.vmap(pl.evaluate, in_axes=(None, None, 0, 0))(
        params, obs, jnp.concatenate([acts, p_acts]), jnp.concatenate([cmds, p_cmds])
    )
    np.testing.assert_allclose(ret, ref[0], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(viol, ref[1], rtol=1e-4, atol=1e-5)
    assert float(jnp.max(viol)) > 0  # the comparison covers constraint values, not only zeros
