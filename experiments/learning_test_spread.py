"""The spread behind the CPU learning test's threshold (tests/test_training.py).

    python experiments/learning_test_spread.py [--seeds 8] [--iterations 40] [--window 10] [--critic-obs C] [--out FILE]

Trains the test's tiny config (tests/test_training.py::tiny) for several seeds at once (one
vmapped program) and, as the control that must fail the test, the same seeds with the learning
rate held at 0 (nothing learns). For each seed it reports the gain of the per-step reward
("reward/total") and of its two tracking terms between the mean of the first and the last ``window``
iterations, and the range
of that gain averaged over every ``group`` of seeds: the test trains ``group`` vmapped seeds and
checks their mean gain. A different CPU changes the floating point and so the trajectory, much as a
different seed does; so the test's threshold is set from this across-seed spread.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root: tests/ is a package
from piploco.trainer import Trainer  # noqa: E402
from tests.test_training import tiny  # noqa: E402  the test's own config, so the two cannot drift


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


METRICS = ("reward/total", "reward/tracking_lin_vel", "reward/tracking_ang_vel")


def gains(trainer: Trainer, keys, iterations: int, window: int, frozen: bool) -> dict[str, tuple]:
    """Per metric: (gain per seed [seeds], curves [seeds, iterations])."""
    fixed = dataclasses.replace(trainer.config.ppo, schedule="fixed")
    if frozen:
        trainer = Trainer(dataclasses.replace(trainer.config, ppo=fixed))

    def run(key):
        ts = trainer.init(key)
        if frozen:
            ts = ts.replace(lr=jnp.zeros_like(ts.lr))
        metrics = trainer.run_chunk(ts, iterations)[1]
        return {m: metrics[m] for m in METRICS}

    out = {}
    for m, r in jax.jit(jax.vmap(run))(keys).items():
        r = np.asarray(r)  # [seeds, iterations]
        out[m] = (r[:, -window:].mean(1) - r[:, :window].mean(1), r)
    return out


def group_range(g: np.ndarray, k: int) -> list[float]:
    """(min, max) of the mean gain over every choice of ``k`` of the seeds: the test averages k."""
    means = [float(np.mean(c)) for c in itertools.combinations(g.tolist(), k)]
    return [min(means), max(means)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--iterations", type=int, default=40)
    ap.add_argument("--window", type=int, default=10)
    ap.add_argument("--group", type=int, default=3, help="seeds per test run (TrainConfig.num_seeds of the test)")
    ap.add_argument(
        "--critic-obs", choices=("himloco", "clean"), default=None, help="env.critic_obs (default: the test's)"
    )
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    cfg = tiny("/tmp/unused", num_iterations=args.iterations)
    if args.critic_obs:
        cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, critic_obs=args.critic_obs))
    trainer = Trainer(cfg)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(args.seeds))
    out = {"cpu": cpu_name(), "jax": jax.__version__, "seeds": args.seeds, "iterations": args.iterations}
    out["window"], out["group"], out["critic_obs"] = args.window, args.group, cfg.env.critic_obs
    out["command"] = " ".join(["python", *sys.argv])
    out["xla_flags"] = os.environ.get("XLA_FLAGS", "")  # the test's compile level: tests/conftest.TRAIN_COMPILE
    for name, frozen in (("learning", False), ("frozen_lr0", True)):
        t0 = time.perf_counter()
        per_metric = gains(trainer, keys, args.iterations, args.window, frozen)
        out[name] = {"wall_s": time.perf_counter() - t0}
        for metric, (g, curves) in per_metric.items():
            out[name][metric] = {
                "gain_per_seed": g.round(5).tolist(),
                "gain_min": float(g.min()),
                "gain_mean": float(g.mean()),
                "gain_max": float(g.max()),
                f"gain_of_{args.group}_seed_means_min_max": group_range(g, args.group),
                "first_window_mean": curves[:, : args.window].mean(1).round(5).tolist(),
                "last_window_mean": curves[:, -args.window :].mean(1).round(5).tolist(),
                "curves": curves.round(6).tolist(),  # [seeds, iterations]: gains at any shorter length
            }
            print(name, metric, json.dumps(out[name][metric][f"gain_of_{args.group}_seed_means_min_max"]), flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
