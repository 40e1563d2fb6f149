"""Training throughput: piploco's trainer against brax's ``ppo.train`` on the same Go1 env, one run.

    python experiments/bench_train.py [--envs 4096] [--steps 24] [--iterations 10]
                                      [--variants none nlm] [--dynamics-stride 1 5] [--solver-iterations N]
                                      [--model-dtype float32 bfloat16] [--cholesky rows xla]
                                      [--no-brax] [--out FILE]

Both train the same piploco `Go1Env` (paper preset: mixed terrain, randomization on) with the
same robots, rollout length (24), minibatches (4), epochs (5), networks ([512, 256, 128] ELU,
asymmetric: actor on ``state``, critic on ``privileged_state``) and observation normalization.
piploco's figure is the median of timed calls of one jitted chunk of ``--iterations`` iterations,
after two warm-up calls; its memory is the chunk program's compiled footprint (XLA's memory
analysis) and the process's device high-water mark after the row (brax runs first, so its row's
peak is its own; a later row's includes the earlier ones'). brax's is its own ``training/sps`` of
the last of three training epochs (the first includes compilation, the second may retrace), with
evaluation off. Env steps per second = robots x steps x iterations / s. ``--dynamics-stride``: one
row per ``model.dynamics_stride`` for each Dreamer variant (NLM / PLM / FLM), the same run;
``--model-dtype``: likewise one row per ``model.compute_dtype`` (the internal model's loss in bfloat16);
``--cholesky``: one row of each piploco trainer per ``env.cholesky`` (MJX's small factorizations by
`piploco.small_linalg`'s kernels, 'rows' (the default) or 'unrolled', or by cuSOLVER, 'xla'), brax's row
on the first.
brax runs the env under its own wrappers (EpisodeWrapper + AutoResetWrapper, which restores a
cached first state), as a brax user would; piploco's trainer uses the env's own fresh-draw reset.

brax 0.14.2's ``ppo.train`` calls ``jax.device_put_replicated`` / ``device_put_sharded``, which
jax 0.10+ no longer has; this script (not the product) installs a small shim for them.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import itertools
import json
import math
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from piploco.config import CHOLESKY, VARIANTS, ConfigError, EnvConfig
from piploco.profiling import compiled_footprint_bytes
from piploco.train import PRESETS
from piploco.trainer import Trainer
from piploco.wrappers import KeepFirstTask

DREAMERS = ("nlm", "plm", "flm")  # the variants with a multi-step dynamics loss


def _shim_device_put() -> None:
    """jax.device_put_replicated / device_put_sharded for brax, on top of jax.device_put."""

    def sharded(shards, devices):
        mesh = jax.sharding.Mesh(np.asarray(devices), ("d",))
        spec = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("d"))
        return jax.tree.map(lambda *xs: jax.device_put(jnp.stack(xs), spec), *shards)

    def replicated(x, devices):
        return sharded([x] * len(devices), devices)

    if not hasattr(jax, "device_put_replicated"):
        jax.device_put_replicated = replicated
    if not hasattr(jax, "device_put_sharded"):
        jax.device_put_sharded = sharded


class BraxObs:
    """The Go1 env with only the flat obs entries brax's normalizer takes ('state', 'privileged_state')."""

    KEYS = ("state", "privileged_state")

    def __init__(self, env):
        self.env = env

    def __getattr__(self, name):
        return getattr(self.env, name)

    @property
    def observation_size(self):
        return {k: v for k, v in self.env.observation_size.items() if k in self.KEYS}

    def _keep(self, state):
        return state.replace(obs={k: state.obs[k] for k in self.KEYS})

    def reset(self, key):
        return self._keep(self.env.reset(key))

    def step(self, state, action):
        return self._keep(self.env.step(state, action))  # the env's step never reads state.obs


def config(
    envs: int,
    steps: int,
    variant: str,
    dynamics_stride: int = 1,
    solver_iterations: int | None = None,
    model_dtype: str = "float32",
    cholesky: str = EnvConfig.cholesky,
):
    cfg = PRESETS["paper"]
    ppo = dataclasses.replace(cfg.ppo, num_envs=envs, num_steps=steps)
    model = dataclasses.replace(cfg.model, variant=variant, dynamics_stride=dynamics_stride, compute_dtype=model_dtype)
    env = dataclasses.replace(cfg.env, cholesky=cholesky)
    env = env if solver_iterations is None else dataclasses.replace(env, solver_iterations=solver_iterations)
    cfg = dataclasses.replace(cfg, ppo=ppo, model=model, env=env)
    cfg.validate()
    return cfg


def bench_piploco(cfg, iterations: int, repeats: int):
    """piploco's trainer on ``cfg`` (a `config`): the median of ``repeats`` timed chunks."""
    trainer = Trainer(cfg)
    ts = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    t0 = time.perf_counter()
    # Compiled once, ahead of the calls: its memory analysis is the chunk program's own footprint.
    chunk = jax.jit(trainer.run_chunk, static_argnums=1, donate_argnums=0).lower(ts, iterations).compile()
    for _ in range(2):
        ts, _ = chunk(ts)
        jax.block_until_ready(ts)
    warm = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ts, m = chunk(ts)
        jax.block_until_ready(ts)
        times.append(time.perf_counter() - t0)
    med = float(np.median(times))
    footprint = compiled_footprint_bytes(chunk)
    return {
        "trainer": "piploco",
        "variant": cfg.model.variant,
        "dynamics_stride": cfg.model.dynamics_stride,
        "model_dtype": cfg.model.compute_dtype,
        "solver_iterations": cfg.env.solver_iterations,
        "cholesky": cfg.env.cholesky,
        "steps_per_s": cfg.ppo.num_envs * cfg.ppo.num_steps * iterations / med,
        "median_chunk_s": med,
        "warmup_s": warm,
        "footprint_gib": None if footprint is None else footprint / 2**30,
        **peak_memory(),
    }


def peak_memory() -> dict:
    """The device's high-water mark so far in this process (None where the backend keeps none, e.g. the
    CPU). Rows run in order in one process, so a later row's peak includes the earlier rows'."""
    stats = jax.devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return {"process_peak_gib": None if peak is None else peak / 2**30}


def bench_brax(
    envs: int, steps: int, iterations: int, solver_iterations: int | None = None, cholesky: str = EnvConfig.cholesky
) -> dict:
    _shim_device_put()
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as ppo

    cfg = config(envs, steps, "none", 1, solver_iterations, cholesky=cholesky)
    p = cfg.ppo
    from piploco.env import Go1Env

    # brax wraps the env its own way (EpisodeWrapper + AutoResetWrapper): the env leaves resets to it.
    env = BraxObs(KeepFirstTask(Go1Env(dataclasses.replace(cfg.env, auto_reset=False))))
    factory = functools.partial(
        ppo_networks.make_ppo_networks,
        policy_hidden_layer_sizes=p.actor_hidden,
        value_hidden_layer_sizes=p.critic_hidden,
        activation=jax.nn.elu,
        policy_obs_key="state",
        value_obs_key="privileged_state",
    )
    per_update = envs * steps
    seen = []

    def progress(num_steps, metrics):
        seen.append((num_steps, time.perf_counter(), {k: float(v) for k, v in metrics.items() if np.ndim(v) == 0}))

    t0 = time.perf_counter()
    ppo.train(
        environment=env,
        num_timesteps=3 * iterations * per_update,
        num_envs=envs,
        episode_length=cfg.env.episode_steps,
        unroll_length=steps,
        batch_size=envs // p.num_minibatches,
        num_minibatches=p.num_minibatches,
        num_updates_per_batch=p.num_epochs,
        learning_rate=p.learning_rate,
        entropy_cost=p.entropy_coef,
        discounting=p.gamma,
        gae_lambda=p.gae_lambda,
        clipping_epsilon=p.clip,
        max_grad_norm=p.max_grad_norm,
        normalize_observations=True,
        bootstrap_on_timeout=False,  # brax masks truncated steps in its loss instead
        network_factory=factory,
        num_evals=4,  # three training epochs: the first compiles, a second may retrace; the last is timed
        run_evals=False,
        progress_fn=progress,
        seed=0,
    )
    total = time.perf_counter() - t0
    sps = [m.get("training/sps") for _, _, m in seen if "training/sps" in m]
    return {
        "trainer": "brax ppo.train",
        "variant": "none",
        "solver_iterations": cfg.env.solver_iterations,
        "cholesky": cfg.env.cholesky,
        "steps_per_s": float(sps[-1]) if sps else float("nan"),
        "all_sps": sps,
        "total_s": total,
        **peak_memory(),  # brax runs first: the process's peak is its own
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--envs", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=24)
    ap.add_argument("--iterations", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--variants", nargs="+", default=["none", "nlm"], choices=list(VARIANTS))
    ap.add_argument("--dynamics-stride", type=int, nargs="+", default=[1], help="model.dynamics_stride per row")
    ap.add_argument("--model-dtype", nargs="+", default=["float32"], help="model.compute_dtype per row")
    ap.add_argument(
        "--solver-iterations",
        type=int,
        default=None,
        help="env.solver_iterations for every row (default: the preset's)",
    )
    ap.add_argument(
        "--cholesky",
        nargs="+",
        default=[EnvConfig.cholesky],
        choices=CHOLESKY,
        help="env.cholesky per row (brax: the first; default EnvConfig's)",
    )
    ap.add_argument("--no-brax", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    try:  # bad settings stop here in one line, before brax's minutes
        for v in args.variants:
            for stride in args.dynamics_stride:
                for dtype in args.model_dtype:
                    for ch in args.cholesky:
                        config(args.envs, args.steps, v, stride, args.solver_iterations, dtype, ch)
    except ConfigError as e:
        sys.exit(f"bench_train.py: {e}")
    dev = jax.devices()[0]
    print(f"device: {dev.device_kind} ({jax.default_backend()}), jax {jax.__version__}", flush=True)
    rows = []

    def save():  # after every row: a run cut short keeps what it measured
        if args.out:
            with open(args.out, "w") as f:
                json.dump(
                    {
                        "device": dev.device_kind,
                        "jax": jax.__version__,
                        "command": " ".join(["python", *sys.argv]),
                        "envs": args.envs,
                        "rows": rows,
                    },
                    f,
                    indent=2,
                )

    if not args.no_brax:  # brax first: a run cut short still has the baseline every ratio needs
        try:
            rows.append(bench_brax(args.envs, args.steps, args.iterations, args.solver_iterations, args.cholesky[0]))
        except Exception as e:  # report, keep piploco's figures
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
            rows.append({"trainer": "brax ppo.train", "variant": "none", "steps_per_s": float("nan"), "error": msg})
        print(json.dumps(rows[-1]), flush=True)
        save()
    for v in args.variants:
        for stride in args.dynamics_stride if v in DREAMERS else [1]:
            for dtype, ch in itertools.product(args.model_dtype if v != "none" else ["float32"], args.cholesky):
                cfg = config(args.envs, args.steps, v, stride, args.solver_iterations, dtype, ch)
                rows.append(bench_piploco(cfg, args.iterations, args.repeats))
                print(json.dumps(rows[-1]), flush=True)
                save()
    brax_sps = next((r["steps_per_s"] for r in rows if r["trainer"].startswith("brax")), float("nan"))
    gib = lambda x: "" if x is None else f"{x:.2f}"  # noqa: E731
    print(
        f"\n{'trainer':>15} {'variant':>16} {'steps/s':>12} {'vs brax':>8} {'program GiB':>12} {'process peak GiB':>17}"
    )
    for r in rows:
        ratio = f"{r['steps_per_s'] / brax_sps:>7.2f}x" if math.isfinite(brax_sps) else f"{'-':>8}"  # --no-brax
        name = r["variant"] + (f"/s{r['dynamics_stride']}" if r.get("dynamics_stride", 1) != 1 else "")
        name += "/bf16" if r.get("model_dtype") == "bfloat16" else ""
        name += f"/{r.get('cholesky', args.cholesky[0])}" if len(args.cholesky) > 1 else ""
        print(
            f"{r['trainer']:>15} {name:>16} {r['steps_per_s']:>12,.0f} {ratio} "
            f"{gib(r.get('footprint_gib')):>12} {gib(r.get('process_peak_gib')):>17}"
        )


if __name__ == "__main__":
    main()
