"""``Trainer(config)``: asymmetric actor-critic PPO co-training the internal model, one jitted program.

Data flows env -> ``rollout`` -> ``compute_gae`` -> ``update_minibatch`` (PPO loss + internal-model
loss, two optimizers, one jitted step). ``Trainer.train(key)`` is a pure function of a key built
from ``lax.scan``, so ``jax.jit(jax.vmap(trainer.train))(keys)`` trains several seeds at once; the
host loop in `piploco.train` runs ``Trainer.run_chunk`` for progress, logging and checkpoints.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from piploco.config import ConfigError, TrainConfig
from piploco.env import Go1Env
from piploco.internal_model import ModelBatch
from piploco.networks import ActorCritic, RunningStats, gaussian_log_prob
from piploco.policy import Policy, split_obs
from piploco.ppo import PPOBatch, adapt_learning_rate, compute_gae, ppo_loss


@struct.dataclass
class TrainState:
    params: dict  # {"ac": actor-critic, "im": internal model}
    opt_ac: Any
    opt_im: Any
    norm_state: RunningStats
    norm_priv: RunningStats
    lr: jax.Array
    env_state: Any
    key: jax.Array
    iteration: jax.Array


class Transition(NamedTuple):
    state: jax.Array
    history: jax.Array
    priv: jax.Array
    velocity: jax.Array
    actor_in: jax.Array
    critic_in: jax.Array
    action: jax.Array
    log_prob: jax.Array
    value: jax.Array
    reward: jax.Array
    done: jax.Array
    truncation: jax.Array
    mean: jax.Array
    std: jax.Array


class Trainer:
    """Holds the static pieces of a run; its methods are pure functions of `TrainState`."""

    def __init__(self, config: TrainConfig, env=None, batch_sharding=None):
        """``env``: any brax-interface env (default: the Go1 env of ``config.env``). ``batch_sharding``: a
        sharding of the robot axis (`piploco.parallel.batch_sharding`), kept through the rollout."""
        config.validate()
        self.config = config
        self.env = env if env is not None else Go1Env(config.env)
        if not isinstance(self.env, Go1Env) and config.model.variant != "none":
            raise ConfigError(
                "model.variant must be 'none' for a non-Go1 environment (the internal model needs Go1 obs)"
            )
        obs_shapes = self.env.observation_size
        if isinstance(obs_shapes, dict):
            self.obs_size = obs_shapes["state"][-1]
            self.priv_size = obs_shapes.get("privileged_state", obs_shapes["state"])[-1]
        else:
            self.obs_size = self.priv_size = int(obs_shapes)
        self.action_size = self.env.action_size
        p = config.ppo
        self.policy = Policy(config, self.obs_size, self.priv_size, self.action_size)
        self.im, self.ac = self.policy.im, self.policy.ac
        self.tx_ac = optax.chain(optax.clip_by_global_norm(p.max_grad_norm), optax.scale_by_adam())
        self.tx_im = optax.chain(optax.clip_by_global_norm(config.model.max_grad_norm), optax.scale_by_adam())
        self._vreset = jax.vmap(self.env.reset)
        self._vstep = jax.vmap(self.env.step)
        self.batch_sharding = batch_sharding

    def _constrain(self, tree):
        return tree if self.batch_sharding is None else jax.lax.with_sharding_constraint(tree, self.batch_sharding)

    # ---- init -----------------------------------------------------------------------------------
    def init(self, key: jax.Array) -> TrainState:
        k_pol, k_env, key = jax.random.split(key, 3)
        params, norm_state, norm_priv = self.policy.init(k_pol)
        n = self.config.ppo.num_envs
        env_state = self._vreset(jax.random.split(k_env, n))
        if self.config.env.random_initial_step and isinstance(self.env, Go1Env):
            steps = jax.random.randint(jax.random.fold_in(k_env, 1), (n,), 0, self.config.env.episode_steps)
            env_state = jax.vmap(self.env.with_episode_step)(env_state, steps)
        return TrainState(
            params=params,
            opt_ac=self.tx_ac.init(params["ac"]),
            opt_im=self.tx_im.init(params["im"]),
            norm_state=norm_state,
            norm_priv=norm_priv,
            lr=jnp.asarray(self.config.ppo.learning_rate, jnp.float32),
            env_state=env_state,
            key=key,
            iteration=jnp.zeros((), jnp.int32),
        )

    def rollout(self, ts: TrainState):
        """``num_steps`` policy steps of every env; returns (env state, key, transitions, metrics)."""

        def step(carry, _):
            env_state, key = carry
            key, k_act = jax.random.split(key)
            with jax.named_scope("act"):
                actor_in, critic_in = self.policy.inputs(ts.params, ts.norm_state, ts.norm_priv, env_state.obs)
                (mean, std), value = self.ac.apply(ts.params["ac"], actor_in, critic_in)
                action = mean + std * jax.random.normal(k_act, mean.shape)
            with jax.named_scope("env_step"):
                nxt = self._constrain(self._vstep(env_state, action))
            s, hist, priv, vel = split_obs(env_state.obs)
            std_b = jnp.broadcast_to(std, mean.shape)
            tr = Transition(
                s,
                hist,
                priv,
                vel,
                actor_in,
                critic_in,
                action,
                gaussian_log_prob(action, mean, std_b),
                value,
                nxt.reward,
                nxt.done,
                nxt.info["truncation"],
                mean,
                std_b,
            )
            m = nxt.metrics
            done_n = jnp.sum(m["episode/done"]) if "episode/done" in m else jnp.zeros(())
            step_metrics = {k: jnp.mean(v) for k, v in m.items() if not k.startswith("episode/")}
            step_metrics.update({k: jnp.sum(v) for k, v in m.items() if k.startswith("episode/")})
            step_metrics["episode/done"] = done_n
            step_metrics["reward/total"] = jnp.mean(nxt.reward)
            return (nxt, key), (tr, step_metrics)

        (env_state, key), (traj, metrics) = jax.lax.scan(
            step, (ts.env_state, ts.key), None, length=self.config.ppo.num_steps
        )
        return env_state, key, traj, metrics

    # ---- update ---------------------------------------------------------------------------------
    def _losses(self, params, mb: PPOBatch, model_batch: ModelBatch):
        """PPO loss on the actor-critic and the internal-model loss, with their metrics."""
        with jax.named_scope("ppo"):
            (mean, std), value = self.ac.apply(params["ac"], mb.actor_in, mb.critic_in)
            loss_ac, metrics = ppo_loss((mean, std), value, mb, self.config.ppo)
        seq = model_batch.actions.shape[:2]  # minibatch rows are time-major [T * B]
        targets = model_batch._replace(
            expert_mean=jax.lax.stop_gradient(mean.reshape(seq + mean.shape[-1:])),
            critic_value=jax.lax.stop_gradient(value.reshape(seq)),
        )
        with jax.named_scope("internal_model"):
            loss_im, im_metrics = self.im.loss(params["im"], targets)
        metrics.update(im_metrics)
        return loss_ac + loss_im, metrics

    def update_minibatch(self, ts: TrainState, mb: PPOBatch, model_batch: ModelBatch, stopped=None):
        """One joint step. With ``stopped`` (a bool scalar: this iteration's actor-critic already stopped;
        None: `ppo.max_kl` off) the actor-critic and its optimizer state stay where they are when it is set
        or when this minibatch's KL (the current actor's from the rollout's, before the step) exceeds
        `ppo.max_kl`; ``metrics['train/kl_stopped']`` then says whether it stays stopped."""
        grads, metrics = jax.grad(self._losses, has_aux=True)(ts.params, mb, model_batch)
        lr = ts.lr
        with jax.named_scope("optimizer"):
            up_ac, opt_ac = self.tx_ac.update(grads["ac"], ts.opt_ac, ts.params["ac"])
            up_im, opt_im = self.tx_im.update(grads["im"], ts.opt_im, ts.params["im"])
            apply = lambda p, u: jax.tree.map(lambda a, b: a - lr * b, p, u)  # noqa: E731
            params = {"ac": apply(ts.params["ac"], up_ac), "im": apply(ts.params["im"], up_im)}
        metrics["train/grad_norm"] = jnp.sqrt(sum(jnp.sum(jnp.square(g)) for g in jax.tree.leaves(grads["ac"])))
        new_lr = adapt_learning_rate(lr, metrics["train/kl"], self.config.ppo)
        if stopped is not None:
            held = stopped | (metrics["train/kl"] > self.config.ppo.max_kl)
            keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(held, b, a), new, old)  # noqa: E731
            params["ac"], opt_ac = keep(params["ac"], ts.params["ac"]), keep(opt_ac, ts.opt_ac)
            metrics["train/kl_stopped"] = held.astype(jnp.float32)
            # the minibatch that stops the actor-critic adapts the rate; the held ones measure nothing new
            new_lr = jnp.where(stopped, lr, new_lr)
        return ts.replace(params=params, opt_ac=opt_ac, opt_im=opt_im, lr=new_lr), metrics

    def iteration(self, ts: TrainState) -> tuple[TrainState, dict]:
        """One PPO iteration: rollout, GAE, epochs x minibatches of the joint update."""
        p = self.config.ppo
        env_state, key, traj, roll_metrics = self.rollout(ts)
        last_actor_in, last_critic_in = self.policy.inputs(ts.params, ts.norm_state, ts.norm_priv, env_state.obs)
        last_value = self.ac.apply(ts.params["ac"], last_critic_in, method=ActorCritic.value)
        del last_actor_in
        # Time-outs are not failures: bootstrap them with the critic (rsl_rl's approximation).
        rewards = traj.reward + p.gamma * traj.value * traj.truncation
        with jax.named_scope("gae"):
            adv, returns = compute_gae(rewards, traj.value, traj.done, last_value, p.gamma, p.gae_lambda)

        s_last, h_last, _, v_last = split_obs(env_state.obs)
        model_full = ModelBatch(
            obs=jnp.concatenate([traj.state, s_last[None]]),
            history=jnp.concatenate([traj.history, h_last[None]]),
            velocity=jnp.concatenate([traj.velocity, v_last[None]]),
            actions=traj.action,
            rewards=traj.reward,
            dones=traj.done,
            expert_mean=traj.mean,
            critic_value=traj.value,
        )
        ppo_full = PPOBatch(
            traj.actor_in, traj.critic_in, traj.action, traj.log_prob, traj.value, adv, returns, traj.mean, traj.std
        )
        n_mb = p.num_minibatches
        per_mb = p.num_envs // n_mb

        def epoch(carry, _):
            ts, stopped, key = carry
            key, k_perm = jax.random.split(key)
            perm = jax.random.permutation(k_perm, p.num_envs).reshape(n_mb, per_mb)

            def minibatch(carry, idx):
                ts, stopped = carry
                take = lambda x: jnp.take(x, idx, axis=1)  # noqa: E731  env axis; whole sequences
                mb = jax.tree.map(lambda x: take(x).reshape((-1,) + x.shape[2:]), ppo_full)
                ts, metrics = self.update_minibatch(ts, mb, jax.tree.map(take, model_full), stopped)
                return (ts, None if stopped is None else metrics["train/kl_stopped"] > 0), metrics

            (ts, stopped), metrics = jax.lax.scan(minibatch, (ts, stopped), perm)
            return (ts, stopped, key), metrics

        stopped = jnp.zeros((), bool) if p.max_kl != float("inf") else None  # ppo.max_kl's early stop, or none
        (ts, _, key), upd_metrics = jax.lax.scan(epoch, (ts, stopped, key), None, length=p.num_epochs)
        curriculum = getattr(self.env, "update_curriculum", None)  # the env's hook between iterations
        if curriculum is not None:
            env_state = curriculum(env_state, roll_metrics)
        if p.normalize_obs:  # after the update, so the stored inputs stay consistent with it
            ts = ts.replace(norm_state=ts.norm_state.update(traj.state), norm_priv=ts.norm_priv.update(traj.priv))
        ts = ts.replace(env_state=env_state, key=key, iteration=ts.iteration + 1)
        return ts, self._summarize(roll_metrics, upd_metrics, ts)

    def _summarize(self, roll, upd, ts: TrainState) -> dict:
        out = {k: jnp.mean(v) for k, v in upd.items()}
        done = jnp.sum(roll.pop("episode/done"))
        for k in [k for k in roll if k.startswith("episode/")]:
            out[k.replace("episode/", "episode/mean_")] = jnp.sum(roll.pop(k)) / jnp.maximum(done, 1)
        out.update({k: jnp.mean(v) for k, v in roll.items()})
        out["episode/count"] = done
        out["train/learning_rate"] = ts.lr
        out["train/action_std"] = jnp.mean(jnp.exp(ts.params["ac"]["params"]["log_std"]))
        return out

    # ---- programs -------------------------------------------------------------------------------
    def run_chunk(self, ts: TrainState, length: int) -> tuple[TrainState, dict]:
        """``length`` iterations in one scan; metrics are stacked [length]."""
        return jax.lax.scan(lambda t, _: self.iteration(t), ts, None, length=length)

    def train(self, key: jax.Array) -> tuple[TrainState, dict]:
        """The whole run as one pure function of a key (vmap it over keys for several seeds)."""
        return self.run_chunk(self.init(key), self.config.num_iterations)
