"""The internal model: velocity estimator v_phi, the Dreamer (NLM / PLM / FLM) and HIMLoco's estimator.

Everything is a pure function of a params dict, so training (`piploco.ppo`) and planning
(`piploco.planner`) call the very same ``dynamics`` / ``reward`` / ``value`` / ``policy``.

A Dreamer step works on a *window* of observations ``[M, obs]`` (newest first): NLM uses M = 1
and its features are o itself; PLM/FLM features are ``[o, z, v]`` with ``z = alpha(window)`` and
``v = v_phi(window)``. Dreaming pushes each predicted observation into the window (paper eq. 1-2).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from piploco import fused_mlp
from piploco.config import ModelConfig
from piploco.go1.obs import LIN_VEL_SCALE, ObsLayout
from piploco.networks import MLP

_AFTER_COMMAND = ObsLayout().command.stop  # o_t opens with the command (HIMLoco's order)


def l2_normalize(x: jax.Array, axis: int = -1) -> jax.Array:
    return x / (jnp.linalg.norm(x, axis=axis, keepdims=True) + 1e-8)


def sinkhorn(scores: jax.Array, eps: float, iters: int, mask: jax.Array | None = None) -> jax.Array:
    """SwAV's Sinkhorn-Knopp on scores [B, K]: soft assignments whose rows sum to 1 and whose
    prototypes share the (masked) batch equally. Rows with ``mask`` False get zero weight."""
    b, k = scores.shape
    mask = jnp.ones(b, bool) if mask is None else mask
    logits = scores / eps
    logits = logits - jnp.max(jnp.where(mask[:, None], logits, -jnp.inf))
    q = jnp.where(mask[:, None], jnp.exp(logits), 0.0).T  # [K, B]
    n = jnp.maximum(jnp.sum(mask), 1)
    q = q / jnp.sum(q)
    for _ in range(iters):
        q = q / jnp.maximum(jnp.sum(q, axis=1, keepdims=True), 1e-12) / k
        q = q / jnp.maximum(jnp.sum(q, axis=0, keepdims=True), 1e-12) / n
    return jax.lax.stop_gradient((q * n).T * mask[:, None])


def swav_loss(z_a, z_b, protos, cfg: ModelConfig, mask) -> jax.Array:
    """Swapped prediction between two L2-normalized views [B, D] against prototypes [K, D]."""
    c = l2_normalize(protos)
    s_a, s_b = z_a @ c.T, z_b @ c.T
    q_a = sinkhorn(s_a, cfg.sinkhorn_eps, cfg.sinkhorn_iters, mask)
    q_b = sinkhorn(s_b, cfg.sinkhorn_eps, cfg.sinkhorn_iters, mask)
    p_a = jax.nn.log_softmax(s_a / cfg.swav_temperature, -1)
    p_b = jax.nn.log_softmax(s_b / cfg.swav_temperature, -1)
    # HIMLoco's -0.5 * mean(q_s log p_t + q_t log p_s): a mean over the samples and the prototypes.
    per = -0.5 * jnp.mean(q_a * p_b + q_b * p_a, -1)
    return jnp.sum(per * mask) / jnp.maximum(jnp.sum(mask), 1)


class ModelBatch(NamedTuple):
    """Whole sequences for the internal-model losses; time-major."""

    obs: jax.Array  # [T+1, B, obs]  (o_T is the observation after the rollout)
    history: jax.Array  # [T+1, B, M, obs]
    velocity: jax.Array  # [T+1, B, 3]
    actions: jax.Array  # [T, B, A]
    rewards: jax.Array  # [T, B]
    dones: jax.Array  # [T, B]  1 where o_{t+1} starts a new episode
    expert_mean: jax.Array  # [T, B, A]  current expert actor's mean (BC target)
    critic_value: jax.Array  # [T, B]  current privileged critic (value target)


class InternalModel:
    """Builds and applies one internal-model variant for observations of ``obs_size``."""

    def __init__(self, cfg: ModelConfig, obs_size: int, action_size: int):
        cfg.validate()
        self.cfg, self.obs_size, self.action_size = cfg, obs_size, action_size
        v, h, hid, est = cfg.variant, cfg.latent_dim, cfg.hidden, cfg.estimator_hidden
        self.window = 1 if v == "nlm" else cfg.history_len
        feat = self.feature_size
        self.nets: dict[str, tuple[MLP, int]] = {}
        if v == "himloco":
            self.nets["enc"] = (MLP(est, 3 + h), cfg.history_len * obs_size)
        if v in ("nlm", "plm", "flm"):
            self.nets["vel"] = (MLP(est, 3), cfg.history_len * obs_size)
            self.nets["dyn"] = (MLP(hid, obs_size), feat + action_size)
            self.nets["pi"] = (MLP(hid, action_size), feat)
            self.nets["rew"] = (MLP(hid, 1), feat + action_size)
            self.nets["val"] = (MLP(hid, 1), feat)
        if v in ("plm", "flm"):
            self.nets["enc"] = (MLP(est, h), self.window * obs_size)
        if v in ("himloco", "plm", "flm"):
            self.nets["target"] = (MLP(est, h), obs_size)

    # ---- sizes ---------------------------------------------------------------------------------
    @property
    def feature_size(self) -> int:
        """Size of the Dreamer's per-step features: o (NLM) or [o, z, v] (PLM/FLM)."""
        if self.cfg.variant in ("plm", "flm"):
            return self.obs_size + self.cfg.latent_dim + 3
        return self.obs_size

    @property
    def extra_size(self) -> int:
        """Size of what the expert actor receives besides o_t: [v_hat, y_t]."""
        v, h, H, n = self.cfg.variant, self.cfg.latent_dim, self.cfg.horizon, self.obs_size
        return {"none": 0, "himloco": 3 + h, "nlm": 3 + H * n, "plm": 3 + h + H * n, "flm": 3 + 2 * h}[v]

    def init(self, key: jax.Array) -> dict:
        params = {}
        keys = jax.random.split(key, len(self.nets) + 1)
        for k, (name, (net, size)) in zip(keys, self.nets.items()):
            params[name] = net.init(k, jnp.zeros(size))
        if self.cfg.variant in ("himloco", "plm", "flm"):
            params["protos"] = l2_normalize(jax.random.normal(keys[-1], (self.cfg.num_prototypes, self.cfg.latent_dim)))
        return params

    def _apply(self, params, name, x):
        """One network on x, computed in its weights' dtype (float32, or bfloat16 where a planner
        casts them) and returned in x's."""
        p = params[name]
        dtype = jax.tree.leaves(p)[0].dtype
        return self.nets[name][0].apply(p, x.astype(dtype)).astype(x.dtype)

    # ---- the Dreamer's pure functions -----------------------------------------------------------
    def velocity(self, params, history: jax.Array) -> jax.Array:
        """v_phi: history [M, obs] -> base linear velocity [3]."""
        if self.cfg.variant == "himloco":  # its encoder predicts the scaled velocity of the critic's obs
            return self._apply(params, "enc", history[: self.cfg.history_len].reshape(-1))[:3] / LIN_VEL_SCALE
        return self._apply(params, "vel", history[: self.cfg.history_len].reshape(-1))

    def encode(self, params, window: jax.Array) -> jax.Array:
        """alpha: window [M, obs] -> L2-normalized latent."""
        if self.cfg.variant == "himloco":
            return l2_normalize(self._apply(params, "enc", window.reshape(-1))[3:])
        return l2_normalize(self._apply(params, "enc", window.reshape(-1)))

    def features(self, params, window: jax.Array, vel_window: jax.Array | None = None) -> jax.Array:
        if self.cfg.variant == "nlm":
            return window[0]
        v = self.velocity(params, window if vel_window is None else vel_window)
        return jnp.concatenate([window[0], self.encode(params, window), v])

    def dynamics(self, params, feat: jax.Array, action: jax.Array) -> jax.Array:
        """d_theta: next observation, predicted as a residual on the current one."""
        return feat[: self.obs_size] + self._apply(params, "dyn", jnp.concatenate([feat, action]))

    def reward(self, params, feat, action) -> jax.Array:
        return self._apply(params, "rew", jnp.concatenate([feat, action]))[0]

    def stack_heads(self, params) -> dict:
        """``params`` plus ``"dyn_rew"``: the dynamics and reward networks' layers side by side, for
        `dynamics_reward`. The two share their input and hidden sizes, so layer 0 becomes one kernel
        [in, 2 h0] and every later layer one [2, h_i, h_i+1] stack (the reward's single output column
        padded to the dynamics' width). The planner stacks once per call, outside its loops."""
        d, r = params["dyn"]["params"], params["rew"]["params"]
        last = len(self.cfg.hidden)
        layers = []
        for i in range(last + 1):
            (kd, bd), (kr, br) = ((x[f"Dense_{i}"]["kernel"], x[f"Dense_{i}"]["bias"]) for x in (d, r))
            if i == 0:
                layers.append((jnp.concatenate([kd, kr], 1), jnp.concatenate([bd, br])))
                continue
            if i == last:
                kr, br = jnp.pad(kr, ((0, 0), (0, kd.shape[1] - 1))), jnp.pad(br, (0, bd.shape[0] - 1))
            layers.append((jnp.stack([kd, kr]), jnp.stack([bd, br])))
        return {**params, "dyn_rew": layers}

    def dynamics_reward(self, params, feat, action) -> tuple[jax.Array, jax.Array]:
        """(`dynamics`, `reward`) of one (feat, action) through ``stack_heads``' layers: one batched
        matmul per layer for both networks, half the planner's matmul launches per dreamed step."""
        layers = (params if "dyn_rew" in params else self.stack_heads(params))["dyn_rew"]
        k0, b0 = layers[0]
        x = jnp.concatenate([feat, action])
        h = jax.nn.elu((x.astype(k0.dtype) @ k0 + b0).reshape(2, -1))
        for i, (k, b) in enumerate(layers[1:], 1):
            h = jnp.einsum("gi,gij->gj", h, k) + b
            if i < len(layers) - 1:
                h = jax.nn.elu(h)
        h = h.astype(feat.dtype)
        return feat[: self.obs_size] + h[0], h[1, 0]

    def pack_fused(self, params) -> dict:
        """``params`` plus ``"fused"``: the dynamics, reward and policy networks padded for
        `fused_mlp` (dynamics and reward share one kernel), in their weights' dtype, and where the
        actions fit the padded observation's spare columns (`rollout_fits`) the policy `shifted` into
        them for `rollout_rows`. The planner packs once per call (``ModelFns.prepare``), outside its
        loops."""
        dr, pi = (fused_mlp.pack(params["dyn"]), fused_mlp.pack(params["rew"])), fused_mlp.pack(params["pi"])
        fused = {"dyn_rew": dr, "pi": (pi,)}
        if self.rollout_fits:
            fused["pi_wide"] = fused_mlp.shifted(pi, self.obs_size, fused_mlp.padded(self.obs_size))
        return {**params, "fused": fused}

    @property
    def rollout_fits(self) -> bool:
        """Whether `rollout_rows` applies: the features are the observation, and the actions fit its
        padded width beside it (the Go1's 45 + 12 in 64)."""
        obs = self.obs_size
        return self.feature_size == obs and fused_mlp.padded(obs + self.action_size) == fused_mlp.padded(obs)

    def dynamics_reward_rows(self, params, feat, action, rows: int = 16, **kernel) -> tuple[jax.Array, jax.Array]:
        """`dynamics` and `reward` of every row of feat [n, f] and action [n, A], through one fused
        kernel (`pack_fused`'s params; ``rows`` per program; ``kernel``: `fused_mlp.fused_mlp`'s
        ``block`` / ``form`` / ``num_warps`` / ``num_stages``)."""
        d, r = fused_mlp.fused_mlp(jnp.concatenate([feat, action], -1), params["fused"]["dyn_rew"], rows, **kernel)
        return feat[:, : self.obs_size] + d, r[:, 0]

    def policy_rows(self, params, feat, rows: int = 16, **kernel) -> jax.Array:
        """`policy` of every row of feat [n, f] through one fused kernel (`pack_fused`'s params;
        ``kernel`` as in `dynamics_reward_rows`)."""
        return fused_mlp.fused_mlp(feat, params["fused"]["pi"], rows, **kernel)[0]

    def reward_rows(self, params, feat, action, rows: int = 16, **kernel) -> jax.Array:
        """`reward` of every row of feat [n, f] and action [n, A] through one fused kernel
        (`pack_fused`'s params; ``kernel`` as in `dynamics_reward_rows`)."""
        (r,) = fused_mlp.fused_mlp(jnp.concatenate([feat, action], -1), params["fused"]["dyn_rew"][1:], rows, **kernel)
        return r[:, 0]

    def rollout_rows(self, params, o0, acts, n_given: int, slots, bounds, rows: int = 16, **kernel):
        """A dreamed horizon of every row of o0 [n, obs] through one fused kernel (`fused_mlp.rollout`,
        `pack_fused`'s params): the first ``n_given`` rows follow their given actions, the others the
        cloned policy plus their noise (``acts`` [H, n, A]: the given actions, then the noise), clipped
        to ``bounds``. ``slots`` = (fill [n, obs], keep [obs], keep_la [obs], place [A, obs], c_la [obs]):
        the command write o * keep + fill before each step and the last-action write o * keep_la +
        a @ place + c_la after it. Returns (o per step after the command write [H, n, obs], actions
        [H, n, A], o after the last step with the command written [n, obs]). ``kernel``:
        `fused_mlp.rollout`'s ``block`` / ``num_warps`` / ``num_stages``."""
        obs, A = self.obs_size, self.action_size
        dyn = params["fused"]["dyn_rew"][0]
        W = dyn.layers[-1][0].shape[1]
        if not self.rollout_fits or o0.shape[-1] != obs:
            raise ValueError(
                f"rollout_rows: the features must be the {obs} observations and {obs} + {A} actions fit {W} columns"
            )
        fill, keep, keep_la, place, c_la = slots
        wide = lambda x, v=0.0: jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, W - obs)], constant_values=v)  # noqa: E731
        acts_w = jnp.zeros((*acts.shape[:-1], W), jnp.float32).at[..., obs : obs + A].set(acts)
        place_w = jnp.zeros((W, W), jnp.float32).at[obs : obs + A, :obs].set(place)
        traj, a, o_h = fused_mlp.rollout(
            wide(o0), acts_w, n_given, wide(fill), wide(keep, 1.0), wide(keep_la, 1.0), place_w, wide(c_la),
            dyn, params["fused"]["pi_wide"], bounds, rows, **kernel,
        )  # fmt: skip
        return traj[..., :obs], a[..., obs : obs + A], o_h[:, :obs]

    def value(self, params, feat) -> jax.Array:
        return self._apply(params, "val", feat)[0]

    def policy(self, params, feat) -> jax.Array:
        return self._apply(params, "pi", feat)

    @staticmethod
    def push(window: jax.Array, obs: jax.Array) -> jax.Array:
        return jnp.concatenate([obs[None], window[:-1]])

    def dream(self, params, window: jax.Array, actions: jax.Array | None = None, horizon: int | None = None):
        """Dream H steps from ``window`` [M, obs]; with ``actions`` [H, A] given, follow them,
        otherwise act with the cloned policy. Returns (observations [H, obs], features [H, f]
        at the dream's start of each step, actions [H, A])."""
        horizon = horizon or self.cfg.horizon

        def step(win, a_given):
            f = self.features(params, win)
            a = self.policy(params, f) if a_given is None else a_given
            o_next = self.dynamics(params, f, a)
            return self.push(win, o_next), (o_next, f, a)

        if actions is None:
            _, out = jax.lax.scan(lambda w, _: step(w, None), window, None, length=horizon)
        else:
            _, out = jax.lax.scan(step, window, actions)
        return out

    # ---- what the actor sees --------------------------------------------------------------------
    def actor_extra(self, params, obs: jax.Array, history: jax.Array, frame_norm=None) -> jax.Array:
        """[v_hat, y_t] for one robot (obs [obs], history [M_env, obs]); callers stop gradients.
        ``frame_norm`` (observations [..., obs] -> the same shape), where given, maps the dreamed observations
        NLM and PLM pass on (`ppo.normalize_dreams`)."""
        v = self.cfg.variant
        if v == "none":
            return jnp.zeros(0)
        if v == "himloco":
            out = self._apply(params, "enc", history[: self.cfg.history_len].reshape(-1))
            return jnp.concatenate([out[:3], l2_normalize(out[3:])])
        window = obs[None] if v == "nlm" else history[: self.window]
        v_hat = self.velocity(params, history)
        dreamed, _, _ = self.dream(params, window)
        seen = dreamed if frame_norm is None else frame_norm(dreamed)
        if v == "nlm":
            return jnp.concatenate([v_hat, seen.reshape(-1)])
        z = self.encode(params, window)
        if v == "plm":
            return jnp.concatenate([v_hat, z, seen.reshape(-1)])
        return jnp.concatenate([v_hat, self.encode(params, dreamed[::-1]), z])  # flm: future and past latents

    # ---- training losses ------------------------------------------------------------------------
    def cast_networks(self, params, dtype) -> dict:
        """``params`` with every network's weights in ``dtype`` (the SwAV prototypes stay as they are);
        `_apply` then computes each network in that dtype and returns its input's."""
        cast = lambda p: jax.tree.map(lambda x: x.astype(dtype), p)  # noqa: E731
        return {k: cast(p) if k in self.nets else p for k, p in params.items()}

    def loss(self, params, batch: ModelBatch) -> tuple[jax.Array, dict[str, jax.Array]]:
        v = self.cfg.variant
        if v == "none":
            return jnp.zeros(()), {}
        if self.cfg.compute_dtype != "float32":  # mixed precision: the gradient flows back through the cast
            params = self.cast_networks(params, jnp.dtype(self.cfg.compute_dtype))
        T = batch.actions.shape[0]
        valid_next = 1.0 - batch.dones  # [T, B]: o_{t+1} continues o_t's episode
        metrics = {}
        if v == "himloco":
            return self._himloco_loss(params, batch, valid_next)

        # Velocity estimator: current true velocity from the history.
        vel_pred = jax.vmap(jax.vmap(lambda h: self.velocity(params, h)))(batch.history[:T])
        vel_err = jnp.mean(jnp.sum(jnp.square(vel_pred - batch.velocity[:T]), -1))
        metrics["model/velocity_rmse"] = jnp.sqrt(vel_err / 3)
        loss = vel_err

        # Multi-step dynamics and reward, from every dynamics_stride-th start t with a full horizon in the
        # rollout.
        H = min(self.cfg.horizon, T)
        starts = jnp.arange(0, T - H + 1, self.cfg.dynamics_stride)
        idx = starts[:, None] + jnp.arange(H)[None]  # [S, H]
        windows = batch.obs[starts][:, :, None] if v == "nlm" else batch.history[starts][:, :, : self.window]
        acts = jnp.swapaxes(batch.actions[idx], 1, 2)  # [S, B, H, A]
        target_obs = jnp.swapaxes(batch.obs[idx + 1], 1, 2)  # [S, B, H, obs]
        target_rew = jnp.swapaxes(batch.rewards[idx], 1, 2)  # [S, B, H]
        alive = jnp.cumprod(jnp.swapaxes(valid_next[idx], 1, 2), -1)  # [S, B, H] o_{t+k+1} valid
        alive_rew = jnp.concatenate([jnp.ones_like(alive[..., :1]), alive[..., :-1]], -1)  # r_{t+k} valid

        def roll(win, a_seq):
            obs_pred, feats, _ = self.dream(params, win, a_seq, H)
            rew_pred = jax.vmap(lambda f, a: self.reward(params, f, a))(feats, a_seq)
            return obs_pred, rew_pred

        obs_pred, rew_pred = jax.vmap(jax.vmap(roll))(windows, acts)
        dyn_err = jnp.sum(jnp.square(obs_pred - target_obs), -1)  # [S, B, H]
        per_step = jnp.sum(dyn_err * alive, (0, 1)) / jnp.maximum(jnp.sum(alive, (0, 1)), 1)
        dyn_loss = jnp.mean(per_step)
        rew_loss = jnp.sum(jnp.square(rew_pred - target_rew) * alive_rew) / jnp.maximum(jnp.sum(alive_rew), 1)
        for k in range(H):
            metrics[f"model/dynamics_error_step{k + 1}"] = per_step[k] / self.obs_size
        metrics["model/dynamics_loss"] = dyn_loss
        metrics["model/reward_error"] = rew_loss

        # Behaviour cloning and value matching on every step's real features.
        wins = batch.obs[:T, :, None] if v == "nlm" else batch.history[:T, :, : self.window]
        feats = jax.vmap(jax.vmap(lambda w, h: self.features(params, w, h)))(wins, batch.history[:T])
        pi = jax.vmap(jax.vmap(lambda f: self.policy(params, f)))(feats)
        val = jax.vmap(jax.vmap(lambda f: self.value(params, f)))(feats)
        bc_loss = jnp.mean(jnp.sum(jnp.square(pi - batch.expert_mean), -1))
        val_loss = jnp.mean(jnp.square(val - batch.critic_value))
        metrics["model/bc_error"] = bc_loss
        metrics["model/value_error"] = val_loss
        loss = loss + dyn_loss + rew_loss + bc_loss + val_loss

        if v in ("plm", "flm"):
            z_a = jax.vmap(jax.vmap(lambda w: self.encode(params, w)))(wins)
            z_b = l2_normalize(self._apply(params, "target", self.target_input(batch)))
            mask = valid_next.reshape(-1) > 0
            c_loss = swav_loss(
                z_a.reshape(-1, z_a.shape[-1]), z_b.reshape(-1, z_b.shape[-1]), params["protos"], self.cfg, mask
            )
            metrics["model/contrastive_loss"] = c_loss
            loss = loss + c_loss
        metrics["model/loss"] = loss
        return loss, metrics

    @staticmethod
    def target_input(batch: ModelBatch) -> jax.Array:
        """The target network's view of o_{t+1}, HIMLoco's ``next_critic_obs[:, 3:48]``: the next
        observation without its command, then the next true base velocity scaled by LIN_VEL_SCALE."""
        T = batch.actions.shape[0]
        nxt = batch.obs[1 : T + 1, :, _AFTER_COMMAND:]
        return jnp.concatenate([nxt, LIN_VEL_SCALE * batch.velocity[1 : T + 1]], -1)

    def _himloco_loss(self, params, batch: ModelBatch, valid_next):
        T = batch.actions.shape[0]
        out = jax.vmap(jax.vmap(lambda h: self._apply(params, "enc", h[: self.cfg.history_len].reshape(-1))))(
            batch.history[:T]
        )
        vel, z_a = out[..., :3], l2_normalize(out[..., 3:])
        z_b = l2_normalize(self._apply(params, "target", self.target_input(batch)))
        mask = valid_next.reshape(-1) > 0
        c_loss = swav_loss(
            z_a.reshape(-1, z_a.shape[-1]), z_b.reshape(-1, z_b.shape[-1]), params["protos"], self.cfg, mask
        )
        # HIMLoco: F.mse_loss (a mean over the 3 axes) against the next step's velocity as the critic
        # sees it, scaled by LIN_VEL_SCALE.
        err = jnp.mean(jnp.square(vel - LIN_VEL_SCALE * batch.velocity[1 : T + 1]), -1)
        vel_loss = jnp.sum(err * valid_next) / jnp.maximum(jnp.sum(valid_next), 1)
        # Report in m/s against the current velocity, like the other variants.
        cur = jnp.mean(jnp.sum(jnp.square(vel / LIN_VEL_SCALE - batch.velocity[:T]), -1))
        loss = vel_loss + c_loss
        return loss, {
            "model/velocity_rmse": jnp.sqrt(cur / 3),
            "model/contrastive_loss": c_loss,
            "model/loss": loss,
        }
