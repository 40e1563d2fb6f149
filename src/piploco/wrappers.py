"""Wrappers that give any brax-interface env what piploco's trainer expects of one."""

from __future__ import annotations

import jax
import jax.numpy as jnp


class AutoReset:
    """Auto-reset and time limit for any brax-interface env whose step does not reset itself.

    A finished env is replaced by ``env.reset`` of a fresh key (no cached first state);
    ``info['truncation']`` flags time-outs.
    """

    def __init__(self, env, episode_length: int = 1000):
        self.env, self.episode_length = env, episode_length

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, key):
        key, k = jax.random.split(key)
        state = self.env.reset(k)
        info = dict(state.info, steps=jnp.zeros(()), truncation=jnp.zeros(()), reset_key=key)
        return state.replace(info=info)

    def step(self, state, action):
        key, k = jax.random.split(state.info["reset_key"])
        nxt = self.env.step(state, action)
        steps = state.info["steps"] + 1
        timeout = steps >= self.episode_length
        done = jnp.maximum(nxt.done, timeout.astype(nxt.done.dtype))
        fresh = self.env.reset(k)
        fresh = fresh.replace(info=dict(nxt.info))
        out = jax.tree.map(lambda a, b: jnp.where(done > 0, a, b), fresh, nxt)
        info = dict(out.info, steps=jnp.where(done > 0, 0.0, steps), reset_key=key)
        info["truncation"] = (timeout & (nxt.done == 0)).astype(jnp.float32)
        return out.replace(done=done, reward=nxt.reward, metrics=nxt.metrics, info=info)


class KeepFirstTask:
    """For brax's AutoResetWrapper around the Go1 env (``EnvConfig(auto_reset=False)``).

    brax resets a finished env by restoring the ``pipeline_state`` and ``obs`` of its first state; it
    knows nothing of the Go1 state's ``task`` (command, curriculum, domain parameters, history). This
    keeps the first task in ``info`` and restores it on the step after a done, with what outlives an
    episode carried over from the task that ended, as the env's own reset does (``env.carry_over``: the
    running key, the curriculum's statistics, the robots' one clock that times HIMLoco's kicks and
    pushes, and a kick drawn on the last step).
    """

    def __init__(self, env):
        if getattr(getattr(env, "config", None), "auto_reset", False):
            raise ValueError("KeepFirstTask wraps an env that does not reset itself: EnvConfig(auto_reset=False)")
        self.env = env

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, key):
        state = self.env.reset(key)
        return state.replace(info=dict(state.info, first_task=state.task, needs_reset=jnp.zeros(())))

    def step(self, state, action):
        first = self.env.carry_over(state.task, state.info["first_task"])
        task = jax.tree.map(lambda a, b: jnp.where(state.info["needs_reset"] > 0, a, b), first, state.task)
        nxt = self.env.step(state.replace(task=task), action)
        return nxt.replace(info=dict(nxt.info, needs_reset=jnp.asarray(nxt.done, jnp.float32)))
