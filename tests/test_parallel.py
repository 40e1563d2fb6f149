"""Data parallel over 4 CPU devices gives the 1-device numbers (a subprocess forces 4 host devices)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

from .conftest import fast_compile_env

SCRIPT = textwrap.dedent(
    """
    import dataclasses, json, sys
    import jax, numpy as np
    from piploco.train import PRESETS, programs
    assert len(jax.devices()) == 4, jax.devices()
    base = PRESETS["cpu"]
    ppo = dataclasses.replace(base.ppo, num_envs=8, num_steps=4, num_minibatches=2, num_epochs=1,
                              actor_hidden=(32,), critic_hidden=(32,))
    model = dataclasses.replace(base.model, horizon=2, hidden=(32,), estimator_hidden=(16,))
    out = {}
    for n in (1, 4):
        cfg = dataclasses.replace(base, ppo=ppo, model=model, num_devices=n, progress=False, tensorboard=False)
        trainer, init, chunk, shard = programs(cfg)
        ts = init(jax.random.PRNGKey(0))
        ts, m = chunk(ts, 2)
        q = ts.env_state.pipeline_state.qpos
        out[n] = {
            "devices": len(q.sharding.device_set),
            "params": [np.asarray(x).ravel().tolist() for x in jax.tree.leaves(ts.params)][:4],
            "qpos": np.asarray(q).ravel().tolist(),
            "loss": np.asarray(m["train/policy_loss"]).tolist(),
        }
    json.dump(out, sys.stdout)
    """
)


def test_one_and_four_devices_give_the_same_numbers():
    env = fast_compile_env(XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    res = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=900)
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    one, four = out["1"], out["4"]
    assert one["devices"] == 1 and four["devices"] == 4  # the robots really are split over 4 devices
    import numpy as np

    for a, b in zip(one["params"], four["params"]):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(one["qpos"], four["qpos"], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(one["loss"], four["loss"], rtol=1e-3, atol=1e-5)
