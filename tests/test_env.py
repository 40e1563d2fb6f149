"""Environment behaviour: shapes, no recompiles, physics sanity, MJX vs MuJoCo C, flags, NaN isolation."""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from piploco.config import CommandConfig, ConfigError, EnvConfig, RandomizationConfig, TerrainConfig, TrainConfig
from piploco.env import NUM_HEIGHTS, PRIVILEGED_EXTRA, Go1Env, command_curriculum
from piploco.go1 import constants as C

from .conftest import NUM, fast_jit


def test_shapes_dtypes_and_no_recompile(randomized):
    s = randomized.fresh()
    a = jnp.zeros((NUM, 12))
    s1 = randomized.step(s, a)
    s2 = randomized.step(s1, a)
    s3 = randomized.step(s2, a)
    assert randomized.step._cache_size() == 1, "step retraced on the 2nd/3rd call"
    for st in (s, s3):
        assert st.obs["state"].shape == (NUM, 45) and st.obs["state"].dtype == jnp.float32
        assert st.obs["history"].shape == (NUM, 6, 45)
        assert st.obs["privileged_state"].shape == (NUM, 45 + PRIVILEGED_EXTRA)
        assert st.obs["velocity"].shape == (NUM, 3)
        assert st.reward.shape == (NUM,) and st.done.shape == (NUM,)
    # reset and step agree leaf by leaf on shape and dtype (what makes jit reuse its program)
    chex.assert_trees_all_equal_shapes_and_dtypes(s, s3)
    assert set(s.metrics) == set(s3.metrics)
    others = (
        {"nan_resets", "barrier_far", "action_abs_max", "terrain_level"}
        | {f"command_{k}" for k in ("vx_max", "score_low", "score_high")}
        | {f"command_check_{k}_{g}" for k in ("score", "episodes") for g in ("low", "high")}
    )
    assert all(k.startswith(("reward/", "episode/")) or k in others for k in s3.metrics)
    assert others <= set(s3.metrics)
    np.testing.assert_allclose(s3.obs["history"][:, 0], s3.obs["state"])
    np.testing.assert_allclose(s3.obs["history"][:, 1], s2.obs["state"])
    # each robot's largest |action| after the clip, the one a runaway actor shows first
    np.testing.assert_allclose(s3.metrics["action_abs_max"], 0.0)
    big = jnp.zeros((NUM, 12)).at[:, 3].set(-1e4).at[0, 5].set(0.7)
    clip = randomized.env.config.clip_actions
    np.testing.assert_allclose(randomized.step(s3, big).metrics["action_abs_max"], clip)
    half = jnp.zeros((NUM, 12)).at[:, 7].set(0.5).at[:, 2].set(-0.25)
    np.testing.assert_allclose(randomized.step(s3, half).metrics["action_abs_max"], 0.5)


def test_pd_stand_upright_for_two_seconds(nominal):
    s = nominal.fresh(1)
    a = jnp.zeros((NUM, 12))
    heights = []
    for _ in range(100):  # 2 s at 50 Hz
        s = nominal.step(s, a)
        heights.append(np.asarray(s.pipeline_state.qpos[:, 2]))
        assert not np.any(np.asarray(s.done)), "a standing robot terminated"
    heights = np.array(heights)
    assert np.all((heights[50:] > 0.25) & (heights[50:] < 0.40)), heights[-1]
    layout = nominal.env.layout
    gravity = np.asarray(s.obs["state"][:, layout.gravity])
    assert np.all(gravity[:, 2] < -0.98), gravity
    # near the nominal pose: Kp = 40 leaves ~0.13 rad of calf sag under the body weight
    np.testing.assert_allclose(np.asarray(s.obs["state"][:, layout.dof_pos]), 0.0, atol=0.2)


def test_one_observation_layout(nominal):
    """o_t's terms, sizes and slices come from piploco.go1.obs, and the env's o_t is its `build`."""
    from piploco.go1.obs import ObsLayout

    full, short = ObsLayout(), ObsLayout(use_ang_vel=False)
    assert (full.size, short.size) == (45, 42) and (EnvConfig().obs_size, EnvConfig(use_ang_vel=False).obs_size) == (
        45,
        42,
    )
    assert (full.command, full.gravity, full.dof_pos, full.dof_vel, full.last_action) == (
        slice(0, 3),
        slice(6, 9),
        slice(9, 21),
        slice(21, 33),
        slice(33, 45),
    )
    assert short.gravity == slice(3, 6) and short.last_action == slice(30, 42) and "ang_vel" not in short.terms
    assert full.noise().shape == (45,) and short.noise().shape == (42,) and full.noise()[full.command].max() == 0
    with pytest.raises(KeyError, match="ang_vel"):
        short.slice("ang_vel")
    s = nominal.fresh(n=2)
    o = np.asarray(s.obs["state"])  # noise-free env: o_t is exactly build(state)
    q = np.asarray(s.pipeline_state.qpos[:, 7:])
    np.testing.assert_allclose(np.asarray(full.joint_angles(o)), q, atol=1e-6)
    o2 = full.set_command(o, jnp.array([1.0, -0.5, 0.2]))
    np.testing.assert_allclose(np.asarray(o2[:, :3]), [[2.0, -1.0, 0.05]] * 2, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(o2[:, 3:]), o[:, 3:])


def test_mjx_matches_mujoco_c(nominal):
    """Same model, same PD law, 40 physics steps (0.2 s) from the home pose dropped 5 cm."""
    env = nominal.env
    m = env.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    d.qpos[2] = 0.35
    dx = mjx.put_data(m, d)
    step = fast_jit(lambda md, tau: mjx.step(env.mjx_model, md.replace(ctrl=tau)))
    kp, kd = env.config.kp, env.config.kd
    for _ in range(40):
        tau = np.clip(kp * (C.NOMINAL_Q - d.qpos[7:]) - kd * d.qvel[6:], -C.TORQUE_LIMIT, C.TORQUE_LIMIT)
        d.ctrl[:] = tau
        mujoco.mj_step(m, d)
        tau_x = jnp.clip(kp * (C.NOMINAL_Q - dx.qpos[7:]) - kd * dx.qvel[6:], -C.TORQUE_LIMIT, C.TORQUE_LIMIT)
        dx = step(dx, tau_x)
    # float32 MJX vs float64 C through contact onset: millimetre agreement on positions
    np.testing.assert_allclose(np.asarray(dx.qpos), d.qpos, atol=5e-3)
    np.testing.assert_allclose(np.asarray(dx.qvel), d.qvel, atol=0.15)


def test_timeout_vs_termination_flags(nominal):
    env = nominal.env
    s = nominal.fresh(2)
    steps = env.config.episode_steps
    task = s.task.replace(step=s.task.step.at[0].set(steps - 1))
    flipped = s.pipeline_state.qpos.at[1, 3:7].set(jnp.array([0.0, 1.0, 0.0, 0.0]))  # upside down
    s = s.replace(task=task, pipeline_state=s.pipeline_state.replace(qpos=flipped))
    out = nominal.step(s, jnp.zeros((NUM, 12)))
    done, trunc = np.asarray(out.done), np.asarray(out.info["truncation"])
    assert done[0] == 1 and trunc[0] == 1, "time-out must be done and truncated"
    assert done[1] == 1 and trunc[1] == 0, "a fall is done, not truncated"
    assert done[2] == 0 and done[3] == 0
    assert out.metrics["episode/fall"][1] == 1 and out.metrics["episode/fall"][0] == 0
    assert np.all(np.asarray(out.task.step[:2]) == 0), "finished robots are reset"
    assert np.asarray(out.metrics["episode/length"])[0] == steps


def test_nan_resets_only_that_robot(nominal):
    s = nominal.fresh(3)
    qvel = s.pipeline_state.qvel.at[0].set(jnp.nan)
    s = s.replace(pipeline_state=s.pipeline_state.replace(qvel=qvel))
    out = nominal.step(s, jnp.zeros((NUM, 12)))
    assert np.asarray(out.metrics["nan_resets"]).tolist() == [1.0, 0.0, 0.0, 0.0]
    assert np.asarray(out.done)[0] == 1
    chex.assert_tree_all_finite((out.obs, out.reward, out.pipeline_state.qpos, out.pipeline_state.qvel))


def test_randomization_ranges(randomized):
    env = randomized.env
    r = env.config.randomization
    d = fast_jit(jax.vmap(env.sample_domain))(jax.random.split(jax.random.PRNGKey(0), 2000))
    for name in ("friction", "payload", "com_shift", "kp_factor", "kd_factor", "motor_strength"):
        v, (lo, hi) = np.asarray(getattr(d, name)), getattr(r, name)
        assert v.min() >= lo and v.max() <= hi, name
        assert v.max() - v.min() > 0.9 * (hi - lo), f"{name} does not cover its range"
    assert set(np.unique(np.asarray(d.delay))) == {0, 1, 2, 3}
    m = fast_jit(jax.vmap(env.randomized_model))(d)
    trunk = env._trunk
    np.testing.assert_allclose(
        np.asarray(m.body_mass[:, trunk]), env.mj_model.body_mass[trunk] + np.asarray(d.payload), rtol=1e-5
    )
    off = Go1Env(dataclasses.replace(env.config, randomization=RandomizationConfig(enabled=False)))
    nd = off.sample_domain(jax.random.PRNGKey(0))
    assert float(nd.friction) == 1.0 and float(nd.payload) == 0.0 and int(nd.delay) == 0


def _yawed(state, yaw: float):
    """``state`` with every trunk turned to ``yaw`` about the vertical."""
    quat = jnp.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    qpos = state.pipeline_state.qpos.at[:, 3:7].set(quat)
    return state.replace(pipeline_state=state.pipeline_state.replace(qpos=qpos))


def test_base_force_is_a_one_substep_kick_in_the_trunk_frame(randomized):
    """HIMLoco's base force (`_disturbance_robots`): drawn for every robot when the one clock reaches a
    multiple of 8 policy steps, seen by the critic in that step's observation only, and acting on the next
    step's first physics substep in the trunk's frame (LOCAL_SPACE): its effect on the base velocity is
    R F dt_physics / M, not the 4x of a force held over the policy step."""
    env = randomized.env
    interval = env.config.randomization.force_interval
    force_slice = slice(env.config.obs_size + 3, env.config.obs_size + 6)  # after o_t and the linear velocity
    s = _yawed(randomized.fresh(seed=3), np.pi / 2)
    # robots of every episode age, the clock one step before a kick is drawn
    s = s.replace(task=s.task.replace(step=jnp.array([0, 3, 250, 799]), clock=jnp.full(NUM, interval - 1)))
    drawn = randomized.step(s, jnp.zeros((NUM, 12)))
    force = np.asarray(drawn.task.force)
    assert np.all(np.abs(force) <= env.config.randomization.base_force) and np.all(np.abs(force).max(1) > 1.0)
    # in N, as HIMLoco's critic sees it (critic_obs 'himloco'; x 0.1 under 'clean')
    np.testing.assert_allclose(np.asarray(drawn.obs["privileged_state"][:, force_slice]), force, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(drawn.task.clock), interval)
    kick = randomized.step(drawn, jnp.zeros((NUM, 12)))  # acts now, once
    quiet = randomized.step(drawn.replace(task=drawn.task.replace(force=jnp.zeros((NUM, 3)))), jnp.zeros((NUM, 12)))
    np.testing.assert_array_equal(np.asarray(kick.task.force), 0.0)  # not drawn again until clock 16
    np.testing.assert_array_equal(np.asarray(kick.obs["privileged_state"][:, force_slice]), 0.0)
    np.testing.assert_array_equal(np.asarray(kick.pipeline_state.xfrc_applied), 0.0)  # nothing held after it
    mass = env.mj_model.body_mass.sum() + np.asarray(s.task.domain.payload)
    world = np.stack([-force[:, 1], force[:, 0]], 1)  # the trunk's x, y turned 90 deg about z
    impulse = world * env.config.physics_dt / mass[:, None]  # the kick's delta-v in x, y
    dv = np.asarray(kick.pipeline_state.qvel[:, :2] - quiet.pipeline_state.qvel[:, :2])
    big = np.abs(impulse) > 0.005
    assert big.sum() >= 3
    ratio = dv[big] / impulse[big]
    assert np.all((ratio > 0.5) & (ratio < 1.6)), ratio  # a held force would give about 4, a world-frame one
    # the wrong components


def test_critic_sees_the_actors_noisy_observation_as_himloco_does_or_the_clean_one(randomized):
    """``critic_obs='himloco'`` (HIMLoco's ``compute_observations``): the critic's o_t is the actor's, noise
    sample and all, its heights carry uniform noise of +-0.1 m x noise level x their scale 5, and the
    force is in N. 'clean': o_t is ``clean_observation`` (noise-free), the heights are noise-free, the
    force x 0.1. Both from the same state, the other slices equal."""
    env = randomized.env
    n = env.config.obs_size
    h = slice(n + 6, n + 6 + NUM_HEIGHTS)  # after o_t, the linear velocity and the force
    s = randomized.step(randomized.fresh(seed=5), jnp.zeros((NUM, 12)))
    s = s.replace(task=s.task.replace(force=jnp.tile(jnp.array([10.0, -20.0, 5.0]), (NUM, 1))))
    clean_env = Go1Env(dataclasses.replace(env.config, critic_obs="clean"))

    def observe(e):
        return jax.jit(jax.vmap(lambda d, t, r: e._observe(d, t, r > 0)[0]["privileged_state"]))(
            s.pipeline_state, s.task, s.done
        )

    him, clean = np.asarray(observe(env)), np.asarray(observe(clean_env))
    o = np.asarray(jax.jit(jax.vmap(env.clean_observation))(s))
    np.testing.assert_allclose(clean[:, :n], o, atol=1e-6)  # 'clean': the noise-free o_t
    noise = him[:, :n] - o  # 'himloco': o_t with the actor's noise, within the layout's bounds
    bound = np.asarray(env.layout.noise()) * 1.0  # noise level 'medium'
    assert np.all(np.abs(noise) <= bound + 1e-6) and np.abs(noise).max() > 0.5 * bound.max()
    dh = (him[:, h] - clean[:, h]).ravel()  # U(-0.5, 0.5): 0.1 m x level 1 x scale 5
    assert np.abs(dh).max() <= 0.5 + 1e-6 and np.abs(dh).max() > 0.45
    assert 0.22 < np.abs(dh).mean() < 0.28, np.abs(dh).mean()  # 0.25 for a uniform draw
    np.testing.assert_allclose(him[:, n + 3 : n + 6], np.asarray(s.task.force), rtol=1e-6)
    np.testing.assert_allclose(clean[:, n + 3 : n + 6], 0.1 * np.asarray(s.task.force), rtol=1e-6)
    np.testing.assert_array_equal(him[:, n : n + 3], clean[:, n : n + 3])  # the linear velocity
    np.testing.assert_array_equal(him[:, h.stop :], clean[:, h.stop :])  # domain and contacts


def test_a_reset_carries_over_what_outlives_an_episode(randomized):
    """``Go1Env.carry_over``, the one list `_auto_reset` and brax's reset (`KeepFirstTask`) both use: the
    key stream, the curriculum's statistics and the one clock from the task that ended, the kick just
    drawn under 'himloco' perturbations only, everything else from the new episode's task."""
    env = randomized.env
    old, fresh = randomized.fresh(seed=1).task, randomized.fresh(seed=2).task
    old = old.replace(
        clock=jnp.full(NUM, 808),
        force=jnp.ones((NUM, 3)),
        curriculum=old.curriculum + 1.0,
        tracking_score=old.tracking_score + 0.5,
        check_sample=old.check_sample + 2.0,
        step=jnp.full(NUM, 77),
    )
    kept = {"key", "curriculum", "tracking_score", "check_sample", "clock", "force"}
    episode = Go1Env(dataclasses.replace(env.config, randomization=RandomizationConfig(perturbation="episode")))
    for e, keeps in ((env, kept), (episode, kept - {"force"})):
        out = jax.vmap(e.carry_over)(old, fresh)
        for f in dataclasses.fields(out):
            want = getattr(old if f.name in keeps else fresh, f.name)
            chex.assert_trees_all_equal(getattr(out, f.name), want)


def test_perturbations_keep_one_clock_across_episodes_or_follow_each_episode():
    """`_perturb` alone, both ``randomization.perturbation`` settings, robots of different episode ages:
    'himloco' pushes and draws kicks by the one clock (every robot at once, HIMLoco's common_step_counter),
    'episode' (runs before session 61) by each robot's episode step, kicking on the drawing step in the
    world frame and holding the force for the observation; ``push_vel`` 0 means no pushes."""
    base = EnvConfig(terrain=TerrainConfig(kind="flat"))
    push_every = int(round(base.randomization.push_interval_s / base.dt))
    out = {}
    for mode, push_vel in (("himloco", 1.0), ("episode", 1.0), ("still", 0.0)):
        rule = "himloco" if mode == "still" else mode
        rand = dataclasses.replace(base.randomization, perturbation=rule, push_vel=push_vel)
        env = Go1Env(dataclasses.replace(base, randomization=rand))
        s = _yawed(jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 4)), np.pi / 2)
        perturb = fast_jit(jax.vmap(env._perturb))
        keys = jax.random.split(jax.random.PRNGKey(1), 4)
        steps = jnp.array([push_every, 5, 8, 16])  # one robot at its episode's push step, one on neither

        def at(clock, force=None, s=s, steps=steps):
            force = jnp.zeros((4, 3)) if force is None else force
            task = s.task.replace(step=steps, clock=jnp.full(4, clock), force=force)
            return s.pipeline_state, task

        out[mode] = {
            "push": perturb(*at(push_every), keys),  # the clock at a push, no robot's episode there but the first
            "draw": perturb(*at(7), keys),  # the clock one step before a kick
            "act": perturb(*at(8, jnp.array([[10.0, 0.0, 0.0]] * 4)), keys),  # a force drawn on the last step
        }
    qvel0 = np.asarray(s.pipeline_state.qvel[:, :2])
    h, e = out["himloco"], out["episode"]
    pushed = lambda r: np.any(np.asarray(r[0].qvel[:, :2]) != qvel0, axis=1)  # noqa: E731
    assert pushed(h["push"]).all() and pushed(e["push"]).tolist() == [True, False, False, False]
    assert not pushed(out["still"]["push"]).any()  # push_vel 0 turns pushes off; it does not stop the robots
    assert not pushed(h["draw"]).any() and not pushed(h["act"]).any()
    # himloco: drawn at clock 7 for every robot, no kick then; the drawn force acts at clock 8, turned by the yaw
    assert np.all(np.abs(np.asarray(h["draw"][1].force)).max(1) > 0) and np.all(np.asarray(h["draw"][2]) == 0)
    np.testing.assert_allclose(np.asarray(h["act"][2]), [[0.0, 10.0, 0.0]] * 4, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(h["act"][1].force), 0.0)
    # episode: robots at episode steps 800, 8 and 16 draw and kick now, in the world frame; the other holds its
    kicked = np.abs(np.asarray(e["act"][2])).max(1) > 0
    assert kicked.tolist() == [True, False, True, True]
    np.testing.assert_array_equal(np.asarray(e["act"][2])[kicked], np.asarray(e["act"][1].force)[kicked])
    np.testing.assert_array_equal(np.asarray(e["act"][1].force)[1], [10.0, 0.0, 0.0])


def test_commands_zero_small_and_heading(randomized):
    env = randomized.env
    cmds, heading = fast_jit(jax.vmap(env.sample_command, (0, None)))(
        jax.random.split(jax.random.PRNGKey(0), 3000), jnp.array([-1.0, 1.0])
    )
    xy = np.linalg.norm(np.asarray(cmds[:, :2]), axis=1)
    assert np.all((xy == 0) | (xy > 0.2))
    assert np.all(np.abs(np.asarray(heading)) <= np.pi)


def test_only_the_high_velocity_group_draws_from_the_widened_range(randomized):
    env = randomized.env
    keys = jax.random.split(jax.random.PRNGKey(3), 4000)
    wide = jnp.array([-2.0, 2.0])
    sample = fast_jit(jax.vmap(env.sample_command, (0, None, None)))  # the group flag is traced: one program
    low, _ = sample(keys, wide, False)
    high, _ = sample(keys, wide, True)
    low, high = np.asarray(low), np.asarray(high)
    assert np.abs(low[:, 0]).max() <= 1.0  # the other 80 % keep commands.vx_range
    assert np.abs(high[:, 0]).max() > 1.9 and np.mean(np.abs(high[:, 0]) >= 1.0) > 0.4
    fast = np.abs(high[:, 0]) >= 1.0
    assert np.all(high[fast, 1] == 0.0) and np.any(high[~fast, 1] != 0.0)  # HIMLoco zeroes vy above 1 m/s
    groups = np.asarray(randomized.fresh(n=NUM).task.high_vel)
    many = fast_jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 2000)).task.high_vel
    assert groups.dtype == bool and 0.17 < float(np.mean(np.asarray(many))) < 0.23


def test_curriculum_statistics_accumulate_per_episode(randomized):
    env, cfg = randomized.env, randomized.env.config
    s = randomized.fresh(seed=5)
    a = jnp.zeros((NUM, 12))
    s1 = randomized.step(s, a)
    s2 = randomized.step(s1, a)
    track = np.asarray(s1.metrics["reward/tracking_lin_vel"] + s2.metrics["reward/tracking_lin_vel"])
    np.testing.assert_allclose(np.asarray(s2.task.ep_tracking), track, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(s2.task.curriculum), [[0.0, 0.0, 2.0, 0.0, 0.0]] * NUM)
    # The next step times every episode out: its score joins the statistics, which outlive the reset.
    s2 = s2.replace(task=s2.task.replace(step=jnp.full(NUM, cfg.episode_steps - 1, jnp.int32)))
    s3 = randomized.step(s2, a)
    assert np.all(np.asarray(s3.done) == 1.0) and np.all(np.asarray(s3.task.ep_tracking) == 0.0)
    total = track + np.asarray(s3.metrics["reward/tracking_lin_vel"])
    score = total / (cfg.episode_steps * cfg.rewards.tracking_lin_vel * env.dt)
    np.testing.assert_allclose(np.asarray(s3.task.curriculum[:, 0]), score, rtol=1e-5)
    # Not a check's step (3 steps since the last check): HIMLoco's sample stays empty.
    np.testing.assert_array_equal(np.asarray(s3.task.curriculum[:, 1:]), [[1.0, 3.0, 0.0, 0.0]] * NUM)
    # On a check's step (an episode length since the last one) the ending episodes join HIMLoco's sample too,
    # and only those: robot 0's episode ends there, the others' go on.
    due = s2.task.curriculum.at[:, 2].set(cfg.episode_steps - 1)
    steps = jnp.full(NUM, 10, jnp.int32).at[0].set(cfg.episode_steps - 1)
    s4 = randomized.step(s2.replace(task=s2.task.replace(curriculum=due, step=steps)), a)
    stats = np.asarray(s4.task.curriculum)
    np.testing.assert_allclose(stats[0, [0, 3]], score[0], rtol=1e-5)
    np.testing.assert_array_equal(stats[0, [1, 2, 4]], [1.0, cfg.episode_steps, 1.0])
    np.testing.assert_array_equal(stats[1:, [0, 1, 3, 4]], 0.0)


def test_training_starts_episodes_at_random_steps(randomized):
    env, cfg = randomized.env, randomized.env.config
    s = randomized.fresh(seed=2)
    late = fast_jit(jax.vmap(env.with_episode_step))(s, jnp.full(NUM, cfg.episode_steps - 1))
    assert np.all(np.asarray(late.task.step) == cfg.episode_steps - 1)
    # The feet's last positions are the reset pose's (a foot velocity from the origin would be ~50 m/s).
    feet = np.asarray(late.task.last_feet_pos)
    nominal = np.asarray(s.pipeline_state.qpos[:, None, :3])
    assert np.all(np.linalg.norm(feet[..., :2] - nominal[..., :2], axis=-1) < 0.6)
    assert np.all(feet[..., 2] < nominal[..., 2] - 0.15)  # under the trunk, not at the origin
    nxt = randomized.step(late, jnp.zeros((NUM, 12)))
    assert np.all(np.asarray(nxt.done) == 1.0)  # the next step times them out
    # Against the reset's placeholder feet (the origin): the foot-velocity penalty would be far larger.
    placeholder = late.replace(task=late.task.replace(last_feet_pos=s.task.last_feet_pos))
    stale = randomized.step(placeholder, jnp.zeros((NUM, 12)))
    right, wrong = (np.abs(np.asarray(x.metrics["reward/foot_clearance"])) for x in (nxt, stale))
    assert np.all(right < 0.1 * wrong), (right, wrong)


def test_command_curriculum_widens_once_per_episode_length_when_both_groups_pass(randomized):
    env, cfg = randomized.env, randomized.env.config
    six = randomized.fresh(n=6)
    task = six.task.replace(high_vel=jnp.array([True, True, False, False, False, False]))
    check = fast_jit(lambda t: env.update_curriculum(six.replace(task=t), {}).task)

    def with_stats(scores, counts, steps, window=None):
        # HIMLoco's sample (episodes ending on the check's step) is `scores`; the window's, when not given, too.
        w_scores, w_counts = window if window is not None else (scores, counts)
        cols = [w_scores, w_counts, jnp.full(6, steps), scores, counts]
        return task.replace(curriculum=jnp.stack([jnp.asarray(c, jnp.float32) for c in cols], -1))

    n = float(cfg.episode_steps)
    passing = ([1.7, 0.0, 0.9, 0.85, 0.0, 0.0], [2.0, 0.0, 1.0, 1.0, 0.0, 0.0])  # means 0.85 and 0.875
    early = check(with_stats(*passing, n - 1))  # not yet an episode length since the last check
    np.testing.assert_array_equal(np.asarray(early.vx_range), np.asarray(task.vx_range))
    assert float(early.curriculum[0, 2]) == n - 1
    grown = check(with_stats(*passing, n))
    np.testing.assert_allclose(np.asarray(grown.vx_range), [[-1.2, 1.2]] * 6, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(grown.tracking_score[0]), [0.875, 0.85], rtol=1e-6)
    assert np.all(np.asarray(grown.curriculum) == 0.0)  # the statistics start over
    # The step count keeps its remainder past the episode length: checks stay an episode length apart.
    np.testing.assert_array_equal(np.asarray(check(with_stats(*passing, n + 7)).curriculum[:, 2]), 7.0)
    # The decision reads HIMLoco's check-step sample, the logged score the window's mean.
    window = ([0.5, 0.0, 0.5, 0.0, 0.0, 0.0], [1.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    lucky = check(with_stats(*passing, n, window=window))
    np.testing.assert_allclose(np.asarray(lucky.vx_range), [[-1.2, 1.2]] * 6, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(lucky.tracking_score[0]), [0.5, 0.5], rtol=1e-6)
    # The sample that decided is kept beside it: each group's check-step mean, then its episode count.
    np.testing.assert_allclose(np.asarray(lucky.check_sample), [[0.875, 0.85, 2.0, 2.0]] * 6, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(early.check_sample), np.asarray(task.check_sample))
    windowed = dataclasses.replace(cfg, commands=dataclasses.replace(cfg.commands, curriculum_sample="window"))
    by_window = fast_jit(lambda t: command_curriculum(t, windowed))(with_stats(*passing, n, window=window))
    np.testing.assert_array_equal(np.asarray(by_window.vx_range), np.asarray(task.vx_range))
    one_fails = check(with_stats([1.7, 0.0, 0.9, 0.5, 0.0, 0.0], passing[1], n))  # low group: 0.7
    np.testing.assert_array_equal(np.asarray(one_fails.vx_range), np.asarray(task.vx_range))
    no_high_episode = check(with_stats([0.0, 0.0, 0.9, 0.85, 0.0, 0.0], [0.0, 0.0, 1.0, 1.0, 0.0, 0.0], n))
    np.testing.assert_array_equal(np.asarray(no_high_episode.vx_range), np.asarray(task.vx_range))
    at_limit = check(with_stats(*passing, n).replace(vx_range=jnp.tile(jnp.array([-1.9, 1.9]), (6, 1))))
    np.testing.assert_allclose(np.asarray(at_limit.vx_range), [[-cfg.commands.max_vx, cfg.commands.max_vx]] * 6)


def test_friction_is_himlocos_effective_contact_friction(randomized):
    # PhysX averages the robot's friction (HIMLoco: 0.2..1.25) with the ground's 1.0.
    lo, hi = RandomizationConfig().friction
    np.testing.assert_allclose([lo, hi], [(0.2 + 1.0) / 2, (1.25 + 1.0) / 2])
    env = randomized.env
    domain = fast_jit(jax.vmap(env.sample_domain))(jax.random.split(jax.random.PRNGKey(2), 500))
    f = np.asarray(domain.friction)
    assert f.min() >= lo and f.max() <= hi and f.max() - f.min() > 0.4
    # MuJoCo takes the larger of the two geoms' frictions: every geom carries the draw, so contacts see it.
    model = env.randomized_model(jax.tree.map(lambda x: x[0], domain))
    np.testing.assert_allclose(np.asarray(model.geom_friction[:, 0]), f[0])


def test_terrain_curriculum_promote_demote_and_wrap(small_mixed_env):
    env = small_mixed_env
    s = fast_jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 3))
    task = s.task.replace(
        level=jnp.array([0, 1, 2]),
        command=jnp.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]),
    )
    origin = task.origin
    # robot 0 walked 3 m (> tile/2 = 2 m): promote; robot 1 stayed: demote; robot 2 at the top walked 3 m.
    base = origin + jnp.array([[3.0, 0.0, 0.0], [0.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    done = jnp.ones(3, bool)
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    _, new = fast_jit(jax.vmap(env._auto_reset))(s.pipeline_state, task, done, base, keys)
    lv = np.asarray(new.level)
    assert lv[0] == 1 and lv[1] == 0 and 0 <= lv[2] < 3
    np.testing.assert_allclose(np.asarray(new.origin[0]), np.asarray(env.terrain.origins[1, task.col[0]]))


@pytest.mark.parametrize(
    "cfg, needle",
    [
        (EnvConfig(noise_level="loud"), "noise_level"),
        (EnvConfig(substeps=0), "substeps"),
        (EnvConfig(collision="mesh"), "collision"),
        (EnvConfig(barrier_bounds="limits"), "barrier_bounds"),
        (EnvConfig(terrain=TerrainConfig(kind="lava")), "terrain.kind"),
        (EnvConfig(terrain=TerrainConfig(proportions=(0.1, -0.2, 0.3, 0.3, 0.1))), "proportions"),
        (EnvConfig(terrain=TerrainConfig(num_rows=-1)), "num_rows"),
        (EnvConfig(randomization=RandomizationConfig(friction=(1.0, 0.5))), "friction"),
        (EnvConfig(randomization=RandomizationConfig(max_delay_substeps=7)), "max_delay"),
        (EnvConfig(randomization=RandomizationConfig(perturbation="isaac")), "perturbation"),
        (EnvConfig(critic_obs="noisy"), "critic_obs"),
        (EnvConfig(cholesky="cusolver"), "cholesky"),
        (EnvConfig(terrain=TerrainConfig(height_sampling="nearest")), "height_sampling"),
        (EnvConfig(commands=CommandConfig(curriculum_sample="all")), "curriculum_sample"),
    ],
)
def test_bad_config_fails_in_one_line(cfg, needle):
    with pytest.raises(ConfigError) as e:
        Go1Env(cfg)
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_collision_variants_contacts():
    """Lying on its back, the full model touches the ground with trunk and legs; the feet-only one cannot."""
    from piploco.go1.model import go1_model

    def contacts(variant, height, flip):
        m = go1_model(variant)
        d = mujoco.MjData(m)
        d.qpos[2], d.qpos[7:] = height, C.NOMINAL_Q
        d.qpos[3:7] = [0.0, 1.0, 0.0, 0.0] if flip else [1.0, 0.0, 0.0, 0.0]
        mujoco.mj_forward(m, d)
        geoms = {g for c in d.contact[: d.ncon] for g in (c.geom1, c.geom2)}
        bodies = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g]) for g in geoms}
        feet = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f) for f in C.FOOT_GEOMS}
        return bodies, geoms, feet, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "terrain")

    bodies, _, _, _ = contacts("full", 0.05, flip=True)
    assert "trunk" in bodies and any(n.endswith(("thigh", "calf", "hip")) for n in bodies), bodies
    _, geoms, feet, terrain = contacts("feet", 0.05, flip=True)
    assert geoms <= feet | {terrain}  # only feet ever collide in the training variant
    bodies, geoms, feet, terrain = contacts("full", 0.29, flip=False)
    assert "trunk" not in bodies and geoms & feet  # standing: feet down, trunk clear


def test_joint_friction_and_limit_switches_drop_their_constraint_rows():
    """The speed switches remove exactly their constraint rows: 12 dry-friction rows, and the limit row
    of a joint pushed past its range (C engine, so no compile)."""
    from piploco.go1.model import go1_model

    def rows(**kw):
        m = go1_model("feet", **kw)
        d = mujoco.MjData(m)
        d.qpos[2], d.qpos[3], d.qpos[7:] = 0.5, 1.0, C.NOMINAL_Q
        d.qpos[9] = C.JOINT_RANGE[2, 0] - 0.1  # FR calf past its lower limit
        mujoco.mj_forward(m, d)
        kinds = d.efc_type[: d.nefc]
        return int(np.sum(kinds == mujoco.mjtConstraint.mjCNSTR_FRICTION_DOF)), int(
            np.sum(kinds == mujoco.mjtConstraint.mjCNSTR_LIMIT_JOINT)
        )

    assert rows() == (12, 1)
    assert rows(frictionloss=False) == (0, 1)
    assert rows(joint_limits=False) == (12, 0)


def test_full_collision_env_terminates_on_trunk_contact():
    """In MJX with collision='full', a robot lying on its side (roll 85 deg: neither the tilt nor the
    height rule fires with these bounds) is terminated by its trunk/hip contact; a standing one is not."""
    cfg = EnvConfig(
        terrain=TerrainConfig(kind="flat"),
        randomization=RandomizationConfig(enabled=False),
        noise_level="none",
        collision="full",
        min_base_height=0.0,
        max_tilt_cos=0.01,
    )
    env = Go1Env(cfg)
    reset, step = fast_jit(jax.vmap(env.reset)), fast_jit(jax.vmap(env.step))
    s = reset(jax.random.split(jax.random.PRNGKey(0), 2))
    half = np.deg2rad(85.0) / 2
    quat = jnp.array([[np.cos(half), np.sin(half), 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    qpos = s.pipeline_state.qpos.at[:, 3:7].set(quat).at[:, :2].set(0.0).at[:, 7:].set(jnp.asarray(C.NOMINAL_Q))
    qpos = qpos.at[:, 2].set(jnp.array([0.095, 0.29]))  # on its side, box just touching / standing
    s = s.replace(pipeline_state=s.pipeline_state.replace(qpos=qpos, qvel=jnp.zeros_like(s.pipeline_state.qvel)))
    out = step(s, jnp.zeros((2, 12)))
    assert np.asarray(out.metrics["episode/fall"]).tolist() == [1.0, 0.0]


def test_trunk_clearance_on_known_poses():
    """control.trunk_clearance: the trunk box's lowest surface point over the terrain. Upright at height z
    it is z - 0.058 (the box's half height); rolled 90 deg, z - 0.098 (its half width); over a 0.1 m
    step under half the box, that much less; the points cover every corner and lie on the faces."""
    from piploco.env import quat_to_mat
    from piploco.go1 import control

    pts, half = control.TRUNK_POINTS, np.array(C.TRUNK_BOX_HALF)
    assert np.all(np.isclose(np.abs(pts), half).any(-1)) and np.all(np.abs(pts) <= half + 1e-6)
    corners = np.array(np.meshgrid(*[[-h, h] for h in half])).reshape(3, -1).T
    assert all(np.any(np.all(np.isclose(pts, c), -1)) for c in corners)
    flat = lambda xy: np.zeros(xy.shape[:-1])  # noqa: E731
    up, rolled = np.eye(3), np.asarray(quat_to_mat(jnp.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0])))
    np.testing.assert_allclose(control.trunk_clearance(np.array([1.0, 2.0, 0.3]), up, flat), 0.3 - 0.058, atol=1e-6)
    np.testing.assert_allclose(control.trunk_clearance(np.array([0.0, 0.0, 0.3]), rolled, flat), 0.3 - 0.098, atol=1e-5)
    step = lambda xy: np.where(xy[..., 0] > 0.05, 0.1, 0.0)  # noqa: E731
    np.testing.assert_allclose(
        control.trunk_clearance(np.zeros(3) + [0, 0, 0.3], up, step), 0.3 - 0.058 - 0.1, atol=1e-6
    )


def test_trunk_termination_ends_only_a_trunk_in_the_ground():
    """termination='trunk' (HIMLoco's rule, kinematic): on flat ground a robot on its side with its trunk
    box 8 mm into the ground ends; a standing one, one tilted 70 deg with the trunk well clear (which the
    'height_tilt' test ends) and one crouched with the trunk clear do not."""
    from piploco.go1 import control

    cfg = EnvConfig(
        terrain=TerrainConfig(kind="flat"),
        randomization=RandomizationConfig(enabled=False),
        noise_level="none",
        termination="trunk",
    )
    env = Go1Env(cfg)
    reset, step = fast_jit(jax.vmap(env.reset)), fast_jit(jax.vmap(env.step))
    s = reset(jax.random.split(jax.random.PRNGKey(0), 4))
    rolls = np.deg2rad([85.0, 0.0, 70.0, 0.0]) / 2
    quat = jnp.stack([jnp.cos(rolls), jnp.sin(rolls), jnp.zeros(4), jnp.zeros(4)], -1)
    qpos = s.pipeline_state.qpos.at[:, 3:7].set(quat).at[:, :2].set(0.0).at[:, 7:].set(jnp.asarray(C.NOMINAL_Q))
    qpos = qpos.at[:, 2].set(jnp.array([0.095, 0.29, 0.40, 0.20]))
    s = s.replace(pipeline_state=s.pipeline_state.replace(qpos=qpos, qvel=jnp.zeros_like(s.pipeline_state.qvel)))
    out = step(s, jnp.zeros((4, 12)))
    assert np.asarray(out.metrics["episode/fall"]).tolist() == [1.0, 0.0, 0.0, 0.0]
    assert control.has_fallen(0.40, -np.cos(np.deg2rad(70.0)), 0.15, 0.5)  # 'height_tilt' would end robot 2
    with pytest.raises(ConfigError, match="env.termination must be"):
        EnvConfig(termination="contact").validate()
    # the unrelaxed barrier under 'trunk' diverged a GPU run (session 58): training refuses it, unless the
    # barrier is off; such a run's config still validates, so its directory loads and evaluates
    trunk = TrainConfig(env=EnvConfig(termination="trunk"))
    trunk.validate()
    with pytest.raises(ConfigError, match="needs a finite env.barrier_relax"):
        trunk.check_trainable()
    for env in (
        dataclasses.replace(trunk.env, barrier_relax=5.0),
        dataclasses.replace(trunk.env, rewards=dataclasses.replace(trunk.env.rewards, barrier=0.0)),
    ):
        TrainConfig(env=env).check_trainable()


def test_training_refuses_one_newton_iteration_under_the_unrelaxed_barrier():
    """Two 1-iteration paper runs from scratch diverged unrelaxed (session 64): the run refuses it before
    any compile, unless the barrier is relaxed or off; such a config still validates (it loads and
    evaluates), and 2 iterations train."""
    one = TrainConfig(env=EnvConfig(solver_iterations=1))
    one.validate()
    with pytest.raises(ConfigError, match="solver_iterations=1 needs a finite env.barrier_relax"):
        one.check_trainable()
    TrainConfig(env=EnvConfig(solver_iterations=2)).check_trainable()
    for env in (
        dataclasses.replace(one.env, barrier_relax=5.0),
        dataclasses.replace(one.env, rewards=dataclasses.replace(one.env.rewards, barrier=0.0)),
    ):
        TrainConfig(env=env).check_trainable()


@pytest.mark.parametrize("suffix", [".mp4", ".gif"])
def test_render_two_robots_headless(tmp_path, suffix):
    from piploco.go1.model import go1_model
    from piploco.render import RenderError, render_frames, render_rollout

    m = go1_model("feet")
    q = np.zeros((6, 2, m.nq))
    q[..., 2], q[..., 3], q[..., 7:] = 0.3, 1.0, C.NOMINAL_Q
    q[:, 1, 0] = np.linspace(0.0, 0.3, 6)  # the second robot walks off in x
    frames = render_frames(m, q[:1], width=64, height=48)
    assert frames.shape == (1, 48, 128, 3) and frames.std() > 1.0  # a picture, not a blank
    out = render_rollout(m, q, tmp_path / f"walk{suffix}", dt=0.02, width=64, height=48)
    assert out.stat().st_size > 500
    with pytest.raises(RenderError, match="must end in"):
        render_rollout(m, q, tmp_path / "walk.avi", dt=0.02)
    with pytest.raises(RenderError, match="qpos must be"):
        render_frames(m, q[..., :5])


def test_import_sets_no_gl_backend_and_a_bad_one_is_one_line(monkeypatch):
    import os
    import subprocess
    import sys

    from piploco.go1.model import go1_model
    from piploco.render import RenderError, render_frames

    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    names = "{'MUJOCO_GL', 'PYOPENGL_PLATFORM'}"
    code = f"import os, piploco, piploco.env, piploco.render; print(sorted({names} & set(os.environ)))"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    monkeypatch.setenv("MUJOCO_GL", "vulkan")
    m = go1_model("feet")
    with pytest.raises(RenderError, match="MUJOCO_GL must be egl, osmesa or glfw") as e:
        render_frames(m, np.zeros((1, m.nq)))
    assert "\n" not in str(e.value)


def test_action_delay_is_redrawn_every_step(randomized):
    s = randomized.fresh(seed=9)
    a = jnp.zeros((NUM, 12))
    delays = []
    for _ in range(8):
        s = randomized.step(s, a)
        delays.append(np.asarray(s.task.domain.delay))
    delays = np.stack(delays)  # [8, NUM]
    assert delays.min() >= 0 and delays.max() <= 3
    assert all(len(set(delays[:, i])) > 1 for i in range(NUM))  # HIMLoco draws it at every step


def test_foot_clearance_uses_foot_velocity_relative_to_the_base(nominal):
    # A robot high in the air, translating at 1.2 m/s without rotating: its feet move with the base, so
    # HIMLoco's foot-clearance term (relative foot speed x height error) stays near 0.
    s = nominal.fresh(seed=1)
    ps = s.pipeline_state
    qpos = ps.qpos.at[:, 2].set(2.0).at[:, 3:7].set(jnp.array([1.0, 0.0, 0.0, 0.0])).at[:, 7:].set(C.NOMINAL_Q)
    qvel = jnp.zeros_like(ps.qvel).at[:, 0].set(1.2)
    s = s.replace(pipeline_state=ps.replace(qpos=qpos, qvel=qvel))
    a = jnp.zeros((NUM, 12))  # PD holds the nominal pose
    s = nominal.step(nominal.step(s, a), a)
    term = np.asarray(s.metrics["reward/foot_clearance"])
    cfg = nominal.env.config
    feet_z = np.asarray(s.pipeline_state.geom_xpos[:, nominal.env._feet, 2] - s.pipeline_state.qpos[:, 2:3])
    world_speed = cfg.rewards.foot_clearance * nominal.env.dt * 1.2 * np.sum((feet_z + 0.20) ** 2, -1)
    assert np.all(np.abs(term) < 0.05 * np.abs(world_speed)), (term, world_speed)


def test_base_height_reads_himlocos_region_under_the_trunk():
    from piploco.terrain import BASE_HEIGHT_POINTS

    assert BASE_HEIGHT_POINTS.shape == (63, 2)
    np.testing.assert_allclose(BASE_HEIGHT_POINTS.min(0), [-0.15, -0.2], atol=1e-6)
    np.testing.assert_allclose(BASE_HEIGHT_POINTS.max(0), [0.15, 0.2], atol=1e-6)
    cfg = EnvConfig(
        terrain=TerrainConfig(kind="step_down", step_height=0.45, step_distance=1.0, curriculum=False),
        randomization=RandomizationConfig(enabled=False),
    )
    env = Go1Env(cfg)
    s = fast_jit(env.reset)(jax.random.PRNGKey(0))
    # 0.5 m before the edge: the 1.6 m scan reaches over the drop, the 0.3 x 0.4 m region does not.
    origin = np.asarray(env.terrain.origins[0, 0])
    qpos = s.pipeline_state.qpos.at[0].set(origin[0] + 0.5).at[1].set(origin[1]).at[2].set(0.45 + 0.3)
    qpos = qpos.at[3:7].set(jnp.array([1.0, 0.0, 0.0, 0.0]))
    kin = env._kinematics(s.pipeline_state.replace(qpos=qpos), s.task)
    assert float(kin["base_height"]) == pytest.approx(0.3, abs=1e-4)
    assert float(qpos[2] - jnp.mean(kin["scan"])) > 0.35  # the scan's mean sees the lower ground
