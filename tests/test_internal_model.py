"""Internal model: shapes per variant, dreams, masks, Sinkhorn, learning on a fixed batch, stop-gradients."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from piploco.config import ConfigError, EnvConfig, ModelConfig, PPOConfig, TerrainConfig, TrainConfig
from piploco.go1.obs import LIN_VEL_SCALE
from piploco.internal_model import InternalModel, ModelBatch, sinkhorn, swav_loss
from piploco.trainer import Trainer

from .conftest import fast_jit

OBS, A, T, B, M = 45, 12, 8, 4, 6


def _batch(key, dones=None):
    ks = jax.random.split(key, 6)
    obs = jax.random.normal(ks[0], (T + 1, B, OBS)) * 0.3
    hist = jnp.stack([jnp.roll(obs, i, axis=0) for i in range(M)], 2)  # newest first
    return ModelBatch(
        obs=obs,
        history=hist,
        velocity=jax.random.normal(ks[1], (T + 1, B, 3)),
        actions=jax.random.normal(ks[2], (T, B, A)),
        rewards=jax.random.normal(ks[3], (T, B)) * 0.01,
        dones=jnp.zeros((T, B)) if dones is None else dones,
        expert_mean=jax.random.normal(ks[4], (T, B, A)),
        critic_value=jax.random.normal(ks[5], (T, B)),
    )


def _model(variant, horizon=3):
    return InternalModel(ModelConfig(variant=variant, horizon=horizon, hidden=(32, 32), estimator_hidden=(16,)), OBS, A)


@pytest.mark.parametrize("variant", ["none", "himloco", "nlm", "plm", "flm"])
def test_shapes_and_finite_loss(variant):
    im = _model(variant)
    p = im.init(jax.random.PRNGKey(0))
    hist = jnp.zeros((max(M, im.cfg.history_len), OBS))
    extra = fast_jit(im.actor_extra)(p, jnp.zeros(OBS), hist)
    assert extra.shape == (im.extra_size,)
    loss, metrics = fast_jit(im.loss)(p, _batch(jax.random.PRNGKey(1)))
    assert np.isfinite(float(loss))
    if variant != "none":
        assert "model/velocity_rmse" in metrics
    if variant in ("nlm", "plm", "flm"):
        assert all(f"model/dynamics_error_step{k}" in metrics for k in (1, 2, 3))
    if variant in ("himloco", "plm", "flm"):
        assert "model/contrastive_loss" in metrics


def test_dream_equals_manual_policy_dynamics():
    im = _model("nlm", horizon=4)
    p = im.init(jax.random.PRNGKey(0))
    o = jax.random.normal(jax.random.PRNGKey(1), (OBS,))
    dreamed, _, acts = im.dream(p, o[None])
    cur = o
    for k in range(4):
        a = im.policy(p, cur)
        cur = im.dynamics(p, cur, a)
        np.testing.assert_allclose(dreamed[k], cur, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(acts[k], a, rtol=1e-5, atol=1e-5)


def test_masks_stop_gradients_across_resets():
    im = _model("nlm", horizon=3)
    p = im.init(jax.random.PRNGKey(0))
    dones = jnp.zeros((T, B)).at[5, 0].set(1.0)  # o_6 of env 0 starts a new episode
    b = _batch(jax.random.PRNGKey(1), dones)

    def dyn_err(o6, b):
        m = im.loss(p, b._replace(obs=b.obs.at[6, 0].set(o6)))[1]
        return sum(m[f"model/dynamics_error_step{k}"] for k in (1, 2, 3))

    # o_6 is a dream target only of starts 3, 4, 5, whose dreams all cross the reset: masked out
    grad = fast_jit(jax.grad(dyn_err))  # d/d o_6, one program for both batches
    np.testing.assert_allclose(grad(b.obs[6, 0], b), 0.0, atol=1e-8)
    # the same observation in a continuing episode is a target and does get gradient
    b = b._replace(dones=jnp.zeros((T, B)))
    assert float(jnp.max(jnp.abs(grad(b.obs[6, 0], b)))) > 0


def test_dynamics_stride_dreams_from_every_strided_start_only():
    """model.dynamics_stride = 3 (T = 8, H = 3: starts 0 and 3 of 0..5): each step's dynamics error and the
    reward error are the mean of the two one-start losses, each the loss on the rollout cut to that start's
    H steps (nothing masked, so every start weighs the same)."""
    b = _batch(jax.random.PRNGKey(1))
    im = _model("nlm", horizon=3)
    strided = InternalModel(dataclasses.replace(im.cfg, dynamics_stride=3), OBS, A)
    p = im.init(jax.random.PRNGKey(0))

    def cut(t):  # the rollout from step t, H steps long: its one start is t
        return ModelBatch(*(x[t : t + 3 + (x.shape[0] > T)] for x in b))

    got = strided.loss(p, b)[1]
    one = [im.loss(p, cut(t))[1] for t in (0, 3)]
    for name in ["model/reward_error"] + [f"model/dynamics_error_step{k}" for k in (1, 2, 3)]:
        np.testing.assert_allclose(got[name], (one[0][name] + one[1][name]) / 2, rtol=1e-5)
    assert abs(float(got["model/dynamics_loss"]) - float(im.loss(p, b)[1]["model/dynamics_loss"])) > 1e-6


@pytest.mark.parametrize("variant", ["nlm", "plm"])
def test_bfloat16_loss_is_mixed_precision_close_to_float32(variant):
    """model.compute_dtype = 'bfloat16': the same losses within bfloat16's rounding (8 bits of mantissa),
    gradients that point the same way, in float32 for the float32 weights, on the same batch."""
    b = _batch(jax.random.PRNGKey(1))
    im = _model(variant)
    low = InternalModel(dataclasses.replace(im.cfg, compute_dtype="bfloat16"), OBS, A)
    p = im.init(jax.random.PRNGKey(0))
    (l32, m32), g32 = fast_jit(jax.value_and_grad(im.loss, has_aux=True))(p, b)
    (l16, m16), g16 = fast_jit(jax.value_and_grad(low.loss, has_aux=True))(p, b)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(g16))
    np.testing.assert_allclose(float(l16), float(l32), rtol=1e-2)
    for name in ("model/dynamics_loss", "model/bc_error", "model/velocity_rmse"):
        np.testing.assert_allclose(float(m16[name]), float(m32[name]), rtol=1e-2)
    flat32, flat16 = (jnp.concatenate([x.ravel() for x in jax.tree.leaves(g)]) for g in (g32, g16))
    cosine = float(flat32 @ flat16 / (jnp.linalg.norm(flat32) * jnp.linalg.norm(flat16)))
    assert cosine > 0.999, cosine
    assert float(jnp.max(jnp.abs(flat32 - flat16))) > 0  # it did compute in bfloat16
    with pytest.raises(ValueError, match="compute_dtype"):
        ModelConfig(compute_dtype="float16").validate()


def test_sinkhorn_marginals():
    scores = jax.random.normal(jax.random.PRNGKey(0), (64, 8))
    q = sinkhorn(scores, 0.05, 50)
    np.testing.assert_allclose(q.sum(1), 1.0, rtol=1e-4)
    # columns are normalized last, so prototype loads are balanced only approximately
    np.testing.assert_allclose(q.sum(0), 64 / 8, rtol=0.15)
    mask = jnp.arange(64) < 40
    qm = sinkhorn(scores, 0.05, 50, mask)
    np.testing.assert_allclose(qm[40:], 0.0)
    np.testing.assert_allclose(qm[:40].sum(1), 1.0, rtol=1e-4)


def _himloco_swap_loss(z_s, z_t, protos, eps=0.05, iters=3, temperature=3.0):
    """HIMLoco's HIMEstimator.update swap loss, line for line in numpy (float64)."""

    def normalize(x):
        return x / np.linalg.norm(x, axis=-1, keepdims=True)

    def knopp(out):
        q = np.exp(out / eps).T
        k, b = q.shape
        q = q / q.sum()
        for _ in range(iters):
            q = q / q.sum(1, keepdims=True) / k
            q = q / q.sum(0, keepdims=True) / b
        return (q * b).T

    def log_softmax(x):
        x = x - x.max(-1, keepdims=True)
        return x - np.log(np.exp(x).sum(-1, keepdims=True))

    w = normalize(protos)
    s_s, s_t = normalize(z_s) @ w.T, normalize(z_t) @ w.T
    q_s, q_t = knopp(s_s), knopp(s_t)
    return -0.5 * np.mean(q_s * log_softmax(s_t / temperature) + q_t * log_softmax(s_s / temperature))


def test_swap_loss_is_himlocos_mean_over_samples_and_prototypes():
    ks = jax.random.split(jax.random.PRNGKey(7), 3)
    z_s, z_t, protos = (np.asarray(jax.random.normal(k, (n, 16)), np.float64) for k, n in zip(ks, (64, 64, 32)))
    cfg = ModelConfig(variant="himloco")
    norm = lambda x: x / np.linalg.norm(x, axis=-1, keepdims=True)  # noqa: E731
    got = swav_loss(jnp.asarray(norm(z_s)), jnp.asarray(norm(z_t)), jnp.asarray(protos), cfg, jnp.ones(64, bool))
    np.testing.assert_allclose(float(got), _himloco_swap_loss(z_s, z_t, protos), rtol=2e-4)


def test_himloco_targets_are_the_next_critic_slice_and_scaled_velocity():
    im = _model("himloco")
    b = _batch(jax.random.PRNGKey(4), dones=jnp.zeros((T, B)).at[3, 1].set(1.0))
    target_in = np.asarray(im.target_input(b))
    np.testing.assert_array_equal(target_in[..., :42], np.asarray(b.obs[1:, :, 3:]))  # no command
    np.testing.assert_allclose(target_in[..., 42:], LIN_VEL_SCALE * np.asarray(b.velocity[1:]), rtol=1e-6)
    # An encoder that outputs 0: the velocity term is HIMLoco's F.mse_loss(0, 2 v_{t+1}) over live steps.
    p = im.init(jax.random.PRNGKey(0))
    p["enc"] = jax.tree.map(jnp.zeros_like, p["enc"])
    loss, m = fast_jit(im.loss)(p, b)
    live = 1.0 - np.asarray(b.dones)
    per = np.mean((LIN_VEL_SCALE * np.asarray(b.velocity[1:], np.float64)) ** 2, -1)
    np.testing.assert_allclose(float(loss - m["model/contrastive_loss"]), (per * live).sum() / live.sum(), rtol=1e-5)
    # The reported error is in m/s against the current velocity.
    rmse = np.sqrt(np.mean(np.square(np.asarray(b.velocity[:T], np.float64))))
    np.testing.assert_allclose(float(m["model/velocity_rmse"]), rmse, rtol=1e-5)


@pytest.mark.parametrize("variant", ["nlm", "himloco"])
def test_losses_decrease_on_a_fixed_batch(variant):
    im = _model(variant)
    p = im.init(jax.random.PRNGKey(0))
    b = _batch(jax.random.PRNGKey(1))
    tx = optax.adam(1e-3)
    st = tx.init(p)

    @fast_jit
    def step(p, st):
        (loss, _), g = jax.value_and_grad(im.loss, has_aux=True)(p, b)
        up, st = tx.update(g, st, p)
        return optax.apply_updates(p, up), st, loss

    losses = []
    for _ in range(60):
        p, st, loss = step(p, st)
        losses.append(float(loss))
    assert losses[-1] < 0.7 * losses[0], (losses[0], losses[-1])


def test_actor_gradients_do_not_reach_the_internal_model():
    cfg = TrainConfig(
        env=EnvConfig(terrain=TerrainConfig(kind="flat")),
        ppo=PPOConfig(num_envs=4, num_minibatches=1, actor_hidden=(16,), critic_hidden=(16,)),
        model=ModelConfig(variant="nlm", horizon=2, hidden=(16,), estimator_hidden=(8,)),
    )
    tr = Trainer(cfg)
    params, ns, npv = tr.policy.init(jax.random.PRNGKey(0))
    obs = {
        "state": jax.random.normal(jax.random.PRNGKey(1), (4, 45)),
        "history": jax.random.normal(jax.random.PRNGKey(2), (4, 6, 45)),
        "privileged_state": jnp.zeros((4, tr.priv_size)),
    }

    def actor_out(params):
        actor_in, _ = tr.policy.inputs(params, ns, npv, obs)
        return jnp.sum(tr.ac.apply(params["ac"], actor_in, method=tr.ac.policy)[0] ** 2) + jnp.sum(actor_in**2)

    g = fast_jit(jax.grad(actor_out))(params)
    assert all(float(jnp.max(jnp.abs(x))) == 0.0 for x in jax.tree.leaves(g["im"]))
    assert any(float(jnp.max(jnp.abs(x))) > 0 for x in jax.tree.leaves(g["ac"]))
    assert tr.policy.actor_in_size == 45 + 3 + 2 * 45


def test_normalize_dreams_puts_the_dreamed_observations_on_the_observations_scale():
    base = TrainConfig(
        env=EnvConfig(terrain=TerrainConfig(kind="flat")),
        ppo=PPOConfig(num_envs=4, num_minibatches=1, actor_hidden=(16,), critic_hidden=(16,)),
        model=ModelConfig(variant="nlm", horizon=2, hidden=(16,), estimator_hidden=(8,)),
    )
    with pytest.raises(ConfigError, match="normalize_dreams needs ppo.normalize_obs"):
        dataclasses.replace(base.ppo, normalize_obs=False, normalize_dreams=True).validate()
    obs = {
        "state": 3.0 * jax.random.normal(jax.random.PRNGKey(1), (4, 45)),
        "history": 3.0 * jax.random.normal(jax.random.PRNGKey(2), (4, 6, 45)),
        "privileged_state": jnp.zeros((4, Trainer(base).priv_size)),
    }
    ins = {}
    for on in (False, True):
        tr = Trainer(dataclasses.replace(base, ppo=dataclasses.replace(base.ppo, normalize_dreams=on)))
        params, ns, npv = tr.policy.init(jax.random.PRNGKey(0))
        ns = ns.update(2.0 + 0.5 * jax.random.normal(jax.random.PRNGKey(3), (64, 45)))  # mean ~2, std ~0.5
        ins[on] = np.asarray(fast_jit(tr.policy.inputs)(params, ns, npv, obs)[0])
    raw = np.asarray(jax.vmap(tr.im.actor_extra, (None, 0, 0))(params["im"], obs["state"], obs["history"]))
    dreams = raw[:, 3:].reshape(4, 2, 45)  # [v_hat (3), 2 dreamed observations]
    np.testing.assert_allclose(ins[False][:, 48:], raw[:, 3:], rtol=1e-5, atol=1e-5)  # off: as trained so far
    np.testing.assert_allclose(ins[True][:, 48:], np.asarray(ns.normalize(dreams)).reshape(4, -1), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ins[True][:, :48], ins[False][:, :48])  # the observation and v_hat as before
    assert np.abs(ins[True][:, 48:]).max() == pytest.approx(5.0)  # clipped at 5 std, like the observation
