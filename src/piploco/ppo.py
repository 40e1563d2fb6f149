"""PPO pieces: GAE, the clipped losses, the KL-adaptive learning rate. Pure, module-level functions."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from piploco.config import PPOConfig
from piploco.networks import gaussian_entropy, gaussian_kl, gaussian_log_prob


def compute_gae(rewards, values, dones, last_value, gamma: float, lam: float):
    """Generalized advantage estimation, time-major.

    rewards, values, dones: [T, ...]; ``dones[t]`` = 1 when the episode ended after step t (the
    next value is then not bootstrapped; time-outs are folded into ``rewards`` beforehand).
    Returns (advantages [T, ...], returns [T, ...]).
    """

    def body(carry, x):
        gae, next_value = carry
        r, v, d = x
        delta = r + gamma * next_value * (1 - d) - v
        gae = delta + gamma * lam * (1 - d) * gae
        return (gae, v), gae

    _, adv = jax.lax.scan(body, (jnp.zeros_like(last_value), last_value), (rewards, values, dones), reverse=True)
    return adv, adv + values


class PPOBatch(NamedTuple):
    actor_in: jax.Array  # [..., actor_in]
    critic_in: jax.Array  # [..., critic_in]
    actions: jax.Array
    log_probs: jax.Array
    values: jax.Array
    advantages: jax.Array
    returns: jax.Array
    mean: jax.Array  # rollout policy mean (for the KL)
    std: jax.Array


def ppo_loss(policy_out, value_pred, batch: PPOBatch, cfg: PPOConfig):
    """(total loss, metrics) from the new policy (mean, std) and value predictions on ``batch``."""
    mean, std = policy_out
    adv = batch.advantages
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    log_prob = gaussian_log_prob(batch.actions, mean, std)
    ratio = jnp.exp(log_prob - batch.log_probs)
    surrogate = -jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - cfg.clip, 1 + cfg.clip) * adv)
    policy_loss = surrogate.mean()
    v_clipped = batch.values + jnp.clip(value_pred - batch.values, -cfg.value_clip, cfg.value_clip)
    value_loss = jnp.maximum(jnp.square(value_pred - batch.returns), jnp.square(v_clipped - batch.returns)).mean()
    entropy = gaussian_entropy(std).mean()
    loss = policy_loss + cfg.value_coef * value_loss - cfg.entropy_coef * entropy
    kl = gaussian_kl(batch.mean, batch.std, mean, std).mean()
    return loss, {
        "train/policy_loss": policy_loss,
        "train/value_loss": value_loss,
        "train/entropy": entropy,
        "train/kl": kl,
        "train/clip_fraction": jnp.mean(jnp.abs(ratio - 1) > cfg.clip),
    }


def adapt_learning_rate(lr: jax.Array, kl: jax.Array, cfg: PPOConfig) -> jax.Array:
    """rsl_rl's schedule: KL > 2 target -> lr / 1.5; KL < target / 2 -> lr * 1.5; within bounds."""
    if cfg.schedule != "adaptive":
        return lr
    lr = jnp.where(kl > 2 * cfg.desired_kl, lr / 1.5, lr)
    lr = jnp.where(kl < cfg.desired_kl / 2, lr * 1.5, lr)
    return jnp.clip(lr, cfg.min_lr, cfg.max_lr)
