"""Small flax networks and the running observation normalizer."""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct


class MLP(nn.Module):
    """ELU MLP; the last layer is linear."""

    hidden: Sequence[int]
    out: int
    kernel_scale: float = 1.0

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for h in self.hidden:
            x = nn.elu(nn.Dense(h)(x))
        init = nn.initializers.variance_scaling(self.kernel_scale, "fan_avg", "uniform")
        return nn.Dense(self.out, kernel_init=init)(x)


class ActorCritic(nn.Module):
    """Gaussian actor (state-independent learnable log std) and a separate privileged critic."""

    action_size: int
    actor_hidden: Sequence[int] = (512, 256, 128)
    critic_hidden: Sequence[int] = (512, 256, 128)
    init_std: float = 1.0

    def setup(self):
        self.actor = MLP(self.actor_hidden, self.action_size, kernel_scale=0.01)
        self.critic = MLP(self.critic_hidden, 1)
        self.log_std = self.param(
            "log_std", lambda _: jnp.full((self.action_size,), jnp.log(self.init_std), jnp.float32)
        )

    def __call__(self, actor_in, critic_in):
        return self.policy(actor_in), self.value(critic_in)

    def policy(self, actor_in):
        """(mean, std) of the action distribution."""
        return self.actor(actor_in), jnp.exp(self.log_std) * jnp.ones(self.action_size)

    def value(self, critic_in):
        return self.critic(critic_in)[..., 0]


def gaussian_log_prob(x, mean, std):
    return jnp.sum(-0.5 * jnp.square((x - mean) / std) - jnp.log(std) - 0.5 * jnp.log(2 * jnp.pi), axis=-1)


def gaussian_entropy(std):
    return jnp.sum(jnp.log(std) + 0.5 * jnp.log(2 * jnp.pi * jnp.e), axis=-1)


def gaussian_kl(mean_old, std_old, mean_new, std_new):
    """KL(old || new) summed over action dims."""
    return jnp.sum(
        jnp.log(std_new / std_old)
        + (jnp.square(std_old) + jnp.square(mean_old - mean_new)) / (2 * jnp.square(std_new))
        - 0.5,
        axis=-1,
    )


@struct.dataclass
class RunningStats:
    """Running mean and variance over a stream of batches (parallel Welford)."""

    mean: jax.Array
    var: jax.Array
    count: jax.Array

    @classmethod
    def create(cls, size: int) -> RunningStats:
        # count is a strong float32: a weak-typed one would not match a restored checkpoint's, and the
        # training program would compile again on resume.
        return cls(jnp.zeros(size), jnp.ones(size), jnp.full((), 1e-4, jnp.float32))

    def update(self, batch: jax.Array) -> RunningStats:
        """Fold in ``batch`` [..., size]."""
        x = batch.reshape(-1, batch.shape[-1])
        n = x.shape[0]
        b_mean, b_var = jnp.mean(x, 0), jnp.var(x, 0)
        total = self.count + n
        delta = b_mean - self.mean
        mean = self.mean + delta * n / total
        m2 = self.var * self.count + b_var * n + jnp.square(delta) * self.count * n / total
        return RunningStats(mean, m2 / total, total)

    def normalize(self, x: jax.Array, clip: float = 5.0) -> jax.Array:
        return jnp.clip((x - self.mean) / jnp.sqrt(self.var + 1e-8), -clip, clip)
