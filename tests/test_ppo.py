"""PPO pieces against hand-worked numbers and plain loops; a probe env with a known optimum; the CLI."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from piploco.config import ConfigError, EnvConfig, ModelConfig, PPOConfig, TrainConfig
from piploco.networks import RunningStats, gaussian_log_prob
from piploco.ppo import PPOBatch, adapt_learning_rate, compute_gae, ppo_loss
from piploco.trainer import Trainer


def test_gae_matches_a_plain_loop():
    rng = np.random.default_rng(0)
    T, N = 7, 3
    r, v = rng.normal(size=(T, N)), rng.normal(size=(T, N))
    d = (rng.random((T, N)) < 0.3).astype(np.float64)
    last = rng.normal(size=N)
    gamma, lam = 0.99, 0.95
    adv_ref = np.zeros((T, N))
    for n in range(N):
        gae = 0.0
        for t in reversed(range(T)):
            nv = last[n] if t == T - 1 else v[t + 1, n]
            delta = r[t, n] + gamma * nv * (1 - d[t, n]) - v[t, n]
            gae = delta + gamma * lam * (1 - d[t, n]) * gae
            adv_ref[t, n] = gae
    adv, ret = compute_gae(jnp.asarray(r), jnp.asarray(v), jnp.asarray(d), jnp.asarray(last), gamma, lam)
    np.testing.assert_allclose(adv, adv_ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ret, adv_ref + v, rtol=1e-5, atol=1e-6)


def test_ppo_loss_hand_worked():
    cfg = PPOConfig(clip=0.2, value_clip=0.2, value_coef=1.0, entropy_coef=0.0)
    # one action dim, two samples; advantages (1, -1) normalize to (0.7071, -0.7071) with std 1 (ddof 0)
    mean_old, std = jnp.zeros((2, 1)), jnp.ones((2, 1))
    actions = jnp.array([[0.5], [0.5]])
    logp_old = gaussian_log_prob(actions, mean_old, std)
    new_mean = jnp.array([[0.5], [0.5]])  # ratio = exp(0.125) = 1.1331 for both
    batch = PPOBatch(
        None,
        None,
        actions,
        logp_old,
        jnp.array([0.0, 0.0]),
        jnp.array([1.0, -1.0]),
        jnp.array([1.0, -0.5]),
        mean_old,
        std,
    )
    loss, m = ppo_loss((new_mean, std), jnp.array([0.5, 0.5]), batch, cfg)
    ratio = np.exp(0.125)
    a = 1 / np.sqrt(1.0 + 1e-16)
    # ratio 1.1331 inside the clip: the surrogate is -ratio * adv per sample
    expected_pg = np.mean([-ratio * a, ratio * a])
    assert float(m["train/policy_loss"]) == pytest.approx(expected_pg, abs=1e-5)
    # value: pred 0.5 from old 0 clipped to 0.2; returns (1, -0.5): max((0.25, 1.0),(0.64, 0.49)) = (0.64, 1.0)
    assert float(m["train/value_loss"]) == pytest.approx((0.64 + 1.0) / 2, rel=1e-5)
    # ratio exp(-1) = 0.368 below the clip: the positive advantage keeps it, the negative one takes 1 - clip
    far = jnp.array([[2.0], [2.0]])
    _, m2 = ppo_loss((far, std), jnp.zeros(2), batch, cfg)
    r2 = np.exp(-0.5 * (0.5 - 2.0) ** 2 + 0.5 * 0.25)
    assert float(m2["train/policy_loss"]) == pytest.approx(np.mean([-r2 * a, 0.8 * a]), abs=1e-5)
    assert float(m2["train/kl"]) == pytest.approx(0.5 * 4.0, rel=1e-5)


def test_adaptive_learning_rate():
    cfg = PPOConfig()
    assert float(adapt_learning_rate(jnp.asarray(1e-3), jnp.asarray(0.05), cfg)) == pytest.approx(1e-3 / 1.5)
    assert float(adapt_learning_rate(jnp.asarray(1e-3), jnp.asarray(0.001), cfg)) == pytest.approx(1.5e-3)
    assert float(adapt_learning_rate(jnp.asarray(1e-3), jnp.asarray(0.01), cfg)) == pytest.approx(1e-3)
    assert float(adapt_learning_rate(jnp.asarray(1e-2), jnp.asarray(0.0), cfg)) == pytest.approx(1e-2)
    assert float(adapt_learning_rate(jnp.asarray(1e-5), jnp.asarray(1.0), cfg)) == pytest.approx(1e-5)
    fixed = PPOConfig(schedule="fixed")
    assert float(adapt_learning_rate(jnp.asarray(1e-3), jnp.asarray(1.0), fixed)) == pytest.approx(1e-3)


def test_running_stats_match_numpy():
    rng = np.random.default_rng(0)
    batches = [rng.normal(2.0, 3.0, size=(50, 4)) for _ in range(5)]
    s = RunningStats.create(4)
    for b in batches:
        s = s.update(jnp.asarray(b))
    allx = np.concatenate(batches)
    np.testing.assert_allclose(s.mean, allx.mean(0), rtol=1e-4)
    np.testing.assert_allclose(s.var, allx.var(0), rtol=1e-3)
    z = s.normalize(jnp.asarray(allx))
    np.testing.assert_allclose(np.asarray(z).mean(0), 0, atol=1e-3)


@struct.dataclass
class ProbeState:
    pipeline_state: jax.Array
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: dict = struct.field(default_factory=dict)
    info: dict = struct.field(default_factory=dict)


class ProbeEnv:
    """One-step bandit: obs x ~ U(-1, 1)^2, reward = -|a - (x0, -x1)|^2; the optimum is a* = (x0, -x1)."""

    observation_size = 2
    action_size = 2

    def reset(self, key):
        x = jax.random.uniform(key, (2,), minval=-1, maxval=1)
        return ProbeState(key, x, jnp.zeros(()), jnp.zeros(()), {}, {})

    def step(self, s, a):
        r = -jnp.sum(jnp.square(a - s.obs * jnp.array([1.0, -1.0])))
        k, _ = jax.random.split(s.pipeline_state)
        return s.replace(pipeline_state=k, reward=r, done=jnp.ones(()))


def test_probe_env_ppo_finds_the_known_optimum():
    from piploco.wrappers import AutoReset

    cfg = TrainConfig(
        ppo=PPOConfig(
            num_envs=64,
            num_steps=8,
            num_minibatches=2,
            num_epochs=4,
            actor_hidden=(32,),
            critic_hidden=(32,),
            init_std=0.5,
            entropy_coef=0.0,
            normalize_obs=False,
        ),
        model=ModelConfig(variant="none"),
        num_iterations=60,
    )
    trainer = Trainer(cfg, env=AutoReset(ProbeEnv(), episode_length=1))
    ts, metrics = jax.jit(trainer.train)(jax.random.PRNGKey(0))
    x = jax.random.uniform(jax.random.PRNGKey(5), (256, 2), minval=-1, maxval=1)
    act = trainer.policy.make_act(ts.params, ts.norm_state, ts.norm_priv)
    err = jnp.mean(jnp.sum(jnp.square(act(x, None) - x * jnp.array([1.0, -1.0])), -1))
    assert float(err) < 0.05, float(err)
    assert float(metrics["reward/total"][-1]) > float(metrics["reward/total"][0])


def test_cli_presets_and_overrides():
    from piploco.train import PRESETS, parse_args

    cfg = parse_args(["--preset", "paper"])
    assert cfg == PRESETS["paper"] and cfg.ppo.num_envs == 4096 and cfg.env.terrain.kind == "mixed"
    cfg = parse_args(
        ["--preset", "cpu", "--ppo.num-envs", "128", "--model.variant", "himloco", "--env.noise-level", "high"]
    )
    assert cfg.ppo.num_envs == 128 and cfg.model.variant == "himloco" and cfg.env.noise_level == "high"
    assert cfg.env.terrain.kind == "flat"
    with pytest.raises(ConfigError, match="num_minibatches"):
        parse_args(["--preset", "cpu", "--ppo.num-envs", "63"]).validate()
    with pytest.raises(ConfigError, match="model.variant"):
        parse_args(["--preset", "cpu", "--model.variant", "dreamer9"]).validate()
    assert parse_args(["--preset", "cpu", "--model.dynamics-stride", "5"]).model.dynamics_stride == 5
    with pytest.raises(ConfigError, match="model.dynamics_stride must be >= 1"):
        parse_args(["--preset", "cpu", "--model.dynamics-stride", "0"]).validate()
    # The env's history must cover the model's window; it is never lengthened behind the user's back.
    with pytest.raises(ConfigError, match="--env.history-len 8"):
        parse_args(["--preset", "cpu", "--model.variant", "flm", "--model.horizon", "8"]).validate()
    parse_args(
        ["--preset", "cpu", "--model.variant", "flm", "--model.horizon", "8", "--env.history-len", "8"]
    ).validate()


def test_keep_first_task_restores_the_task_after_a_done():
    """What brax's AutoResetWrapper cannot restore (the Go1 state's task) comes back from info, with what
    the env carries over from the task that ended (here the key and the robots' one clock run on); the
    Go1 env's own list is the one its auto-reset uses."""
    from flax import struct

    from piploco.wrappers import KeepFirstTask

    @struct.dataclass
    class Task:
        key: jax.Array
        steps: jax.Array
        clock: jax.Array

    @struct.dataclass
    class State:
        task: Task
        done: jax.Array
        info: dict

    class Counter:  # done on its third step; its task counts steps
        config = EnvConfig(auto_reset=False)

        def reset(self, key):
            return State(Task(key, jnp.zeros(()), jnp.zeros(())), jnp.zeros(()), {})

        def step(self, state, action):
            steps, clock = state.task.steps + 1, state.task.clock + 1
            done = (steps >= 3).astype(jnp.float32)
            return state.replace(task=state.task.replace(steps=steps, clock=clock), done=done)

        def carry_over(self, task, fresh):
            return fresh.replace(key=task.key, clock=task.clock)

    env = KeepFirstTask(Counter())
    s = env.reset(jax.random.PRNGKey(0))
    seen = []
    for _ in range(5):
        s = env.step(s, None)
        seen.append((int(s.task.steps), int(s.task.clock), float(s.info["needs_reset"])))
    assert seen == [(1, 1, 0.0), (2, 2, 0.0), (3, 3, 1.0), (1, 4, 0.0), (2, 5, 0.0)]
    with pytest.raises(ValueError, match="auto_reset=False"):
        KeepFirstTask(type("AutoResetting", (), {"config": EnvConfig()})())
