"""Every internal-model variant's whole training program traces under vmapped seeds (shapes only)."""

from __future__ import annotations

import dataclasses

import jax
import pytest

from piploco.trainer import Trainer

from .conftest import tiny_train_config


@pytest.mark.parametrize("variant", ["none", "himloco", "nlm", "plm", "flm"])
def test_every_variant_trains_under_vmapped_seeds(variant, tmp_path):
    """jax.vmap(trainer.train) over seed keys traces for every variant (jax.eval_shape: no compile)."""
    cfg = tiny_train_config(tmp_path, num_iterations=2)
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, variant=variant))
    trainer = Trainer(cfg)
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    ts, metrics = jax.eval_shape(jax.vmap(trainer.train), keys)
    assert ts.iteration.shape == (3,) and metrics["train/policy_loss"].shape == (3, 2)
    assert jax.tree.leaves(ts.params["ac"])[0].shape[0] == 3
    if variant != "none":
        assert metrics["model/velocity_rmse"].shape == (3, 2)
