"""Internal model: shapes per variant, dreams, masks, Sinkhorn, learning on a fixed batch, stop-gradients."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from piploco.config import EnvConfig, ModelConfig, PPOConfig, TerrainConfig, TrainConfig
from piploco.internal_model import InternalModel, ModelBatch, sinkhorn
from piploco.trainer import Trainer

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
    extra = im.actor_extra(p, jnp.zeros(OBS), hist)
    assert extra.shape == (im.extra_size,)
    loss, metrics = im.loss(p, _batch(jax.random.PRNGKey(1)))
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

    def dyn_err(o6):
        m = im.loss(p, b._replace(obs=b.obs.at[6, 0].set(o6)))[1]
        return sum(m[f"model/dynamics_error_step{k}"] for k in (1, 2, 3))

    # o_6 is a dream target only of starts 3, 4, 5, whose dreams all cross the reset: masked out
    np.testing.assert_allclose(jax.grad(dyn_err)(b.obs[6, 0]), 0.0, atol=1e-8)
    # the same observation in a continuing episode is a target and does get gradient
    b = b._replace(dones=jnp.zeros((T, B)))
    assert float(jnp.max(jnp.abs(jax.grad(dyn_err)(b.obs[6, 0])))) > 0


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


@pytest.mark.parametrize("variant", ["nlm", "himloco"])
def test_losses_decrease_on_a_fixed_batch(variant):
    im = _model(variant)
    p = im.init(jax.random.PRNGKey(0))
    b = _batch(jax.random.PRNGKey(1))
    tx = optax.adam(1e-3)
    st = tx.init(p)

    @jax.jit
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

    g = jax.grad(actor_out)(params)
    assert all(float(jnp.max(jnp.abs(x))) == 0.0 for x in jax.tree.leaves(g["im"]))
    assert any(float(jnp.max(jnp.abs(x))) > 0 for x in jax.tree.leaves(g["ac"]))
    assert tr.policy.actor_in_size == 45 + 3 + 2 * 45
