"""The policy on its own: the networks that act, their inputs, the acting function, and nothing of training.

As brax's ``make_inference_fn`` stands apart from its training loop, `Policy` is what deployment,
evaluation and export need: built from a run's `TrainConfig` alone (`Policy.for_go1`), it holds the
internal model (velocity estimator / encoder, and the NLM Dreamer) and the actor-critic, builds the
actor input from an observation dict, and turns trained weights into ``act(obs, key) -> action``.
The trainer owns one and optimizes its weights; `piploco.checkpoint.load_policy` restores them.
Weights are a dict ``{"params": {"ac": ..., "im": ...}, "norm_state": RunningStats, "norm_priv": RunningStats}``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from piploco.config import TrainConfig
from piploco.env import PRIVILEGED_EXTRA
from piploco.go1 import constants as C
from piploco.internal_model import InternalModel
from piploco.networks import ActorCritic, RunningStats


def split_obs(obs) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """(state, history, privileged, velocity) of a Go1 obs dict, or of any brax env's obs.

    A plain array is used for actor and critic; a dict with 'state' / 'privileged_state' (brax and
    mujoco_playground's convention) is split; missing history/velocity become stand-ins.
    """
    if isinstance(obs, dict):
        s = obs["state"]
        priv = obs.get("privileged_state", s)
    else:
        s = priv = obs
    hist = obs["history"] if isinstance(obs, dict) and "history" in obs else s[..., None, :]
    vel = obs["velocity"] if isinstance(obs, dict) and "velocity" in obs else jnp.zeros(s.shape[:-1] + (3,))
    return s, hist, priv, vel


class Policy:
    """The acting networks of a run, for observations of ``obs_size`` (critic: ``priv_size``)."""

    def __init__(self, config: TrainConfig, obs_size: int, priv_size: int, action_size: int):
        p = config.ppo
        self.config = config
        self.obs_size, self.priv_size, self.action_size = obs_size, priv_size, action_size
        self.im = InternalModel(config.model, obs_size, action_size)
        self.ac = ActorCritic(action_size, p.actor_hidden, p.critic_hidden, p.init_std)

    @classmethod
    def for_go1(cls, config: TrainConfig) -> Policy:
        """The policy of a Go1 run: sizes from the config alone (no env, no terrain, no optimizer)."""
        n = config.env.obs_size
        return cls(config, n, n + PRIVILEGED_EXTRA, C.NUM_JOINTS)

    @property
    def actor_in_size(self) -> int:
        return self.obs_size + self.im.extra_size

    def init(self, key: jax.Array):
        """(params, state normalizer, privileged normalizer) of a fresh policy."""
        k_ac, k_im = jax.random.split(key)
        params = {
            "ac": self.ac.init(k_ac, jnp.zeros(self.actor_in_size), jnp.zeros(self.priv_size)),
            "im": self.im.init(k_im),
        }
        return params, RunningStats.create(self.obs_size), RunningStats.create(self.priv_size)

    def inputs(self, params, norm_state, norm_priv, obs):
        """(actor input, critic input) for a batch of observations; internal-model outputs carry no gradient."""
        s, hist, priv, _ = split_obs(obs)
        frame_norm = norm_state.normalize if self.config.ppo.normalize_dreams else None
        extra = jax.vmap(lambda s1, h1: self.im.actor_extra(params["im"], s1, h1, frame_norm))(s, hist)
        extra = jax.lax.stop_gradient(extra)
        if self.config.ppo.normalize_obs:
            s, priv = norm_state.normalize(s), norm_priv.normalize(priv)
        return jnp.concatenate([s, extra], -1), priv

    def make_act(self, params, norm_state, norm_priv, deterministic: bool = True):
        """A batched acting function ``act(obs, key) -> action`` from trained weights (``**weights``)."""

        def act(obs, key):
            actor_in, _ = self.inputs(params, norm_state, norm_priv, obs)
            mean, std = self.ac.apply(params["ac"], actor_in, method=ActorCritic.policy)
            return mean if deterministic else mean + std * jax.random.normal(key, mean.shape)

        return act
