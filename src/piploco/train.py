"""``python -m piploco.train [--preset paper|cpu] [--field.sub value ...]``

Presets: ``paper`` (4096 robots, mixed terrain curriculum, 2000 iterations of 100 steps; the
default on a GPU) and ``cpu`` (a small flat-ground run that finishes in minutes on 2 cores; the
default without a GPU). Every config field can be overridden; ``--help`` lists them all.
"""

from __future__ import annotations

import argparse
import dataclasses
import fcntl
import functools
import json
import os
import socket
import sys
import time
from pathlib import Path
from typing import NoReturn

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from piploco.checkpoint import Checkpointer, CheckpointError, check_resumable, initial_weights, read_config
from piploco.config import (
    ConfigError,
    EnvConfig,
    ModelConfig,
    PPOConfig,
    RandomizationConfig,
    RewardScales,
    TerrainConfig,
    TrainConfig,
    cli,
    host_defaults,
)
from piploco.parallel import batch_sharding, mesh_for, state_shardings
from piploco.trainer import Trainer

PRESETS = {
    "paper": TrainConfig(run_dir="runs/paper"),
    "cpu": TrainConfig(
        env=EnvConfig(
            terrain=TerrainConfig(kind="flat"),
            # No kicks, pushes or action delay: the small run learns to walk in minutes.
            randomization=RandomizationConfig(base_force=0.0, push_vel=0.0, max_delay_substeps=0),
            noise_level="low",
            # A fall penalty: with 64 robots, negative per-step totals otherwise teach falling early.
            rewards=RewardScales(termination=-200.0),
            # 60 iterations of 24 steps span 1.4 episodes: every robot's first one is whole.
            random_initial_step=False,
        ),
        ppo=PPOConfig(
            num_envs=64,
            num_steps=24,
            num_minibatches=2,
            num_epochs=4,
            actor_hidden=(128, 128),
            critic_hidden=(128, 128),
        ),
        model=ModelConfig(variant="nlm", horizon=3, hidden=(128, 128)),
        num_iterations=60,
        log_every=10,
        checkpoint_every=30,
        run_dir="runs/cpu",
    ),
}

KEY_METRICS = {
    "reward": "reward/total",
    "return": "episode/mean_return",
    "len": "episode/mean_length",
    "lin": "reward/tracking_lin_vel",
    "ang": "reward/tracking_ang_vel",
    "level": "terrain_level",
    "vx": "command_vx_max",
    "lr": "train/learning_rate",
    "kl": "train/kl",
}
FINITE_CHECK = ("train/policy_loss", "train/value_loss", "model/loss")


def default_preset() -> str:
    return "paper" if jax.default_backend() == "gpu" else "cpu"


def parse_args(argv: list[str]) -> TrainConfig:
    """Preset first, then tyro over the dataclasses for every override and `--help`."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset", choices=sorted(PRESETS), default=None)
    known, rest = pre.parse_known_args(argv)
    preset = known.preset or default_preset()
    description = f"Train PIP-Loco (preset {preset!r}; choose with --preset {{{','.join(sorted(PRESETS))}}})."
    return cli(TrainConfig, default=PRESETS[preset], args=rest, description=description)


def chunk_summary(metrics: dict, num_seeds: int) -> dict:
    """One history entry from a chunk's metrics ([iterations], or [seeds, iterations]): each metric
    averaged over the chunk's iterations and over seeds; with several seeds also the std over seeds
    (``<metric>/seed_std``) and every seed's chunk mean (``per_seed``)."""
    entry, per_seed = {}, {}
    for k, v in metrics.items():
        v = np.asarray(v, np.float64).reshape(num_seeds, -1) if num_seeds > 1 else np.asarray(v, np.float64)
        if num_seeds > 1:
            seed_means = v.mean(-1)
            entry[f"{k}/seed_std"] = float(seed_means.std())
            per_seed[k] = seed_means.tolist()
        entry[k] = float(v.mean())
    if per_seed:
        entry["per_seed"] = per_seed
    return entry


def _per_iteration(metrics: dict, num_seeds: int) -> dict:
    """Each metric per iteration of the chunk, averaged over seeds (for TensorBoard)."""
    return {k: np.asarray(v).mean(0) if num_seeds > 1 else np.asarray(v) for k, v in metrics.items()}


def programs(config: TrainConfig):
    """(trainer, jitted init, jitted chunk) for a config, shared by every run whose programs are the same.

    Fields that only steer the host loop (run_dir, resume, iterations, ...) do not enter the key,
    so a resumed run, a test or a notebook reuses the compiled programs of an earlier run.
    """
    return _programs(dataclasses.replace(config, **host_defaults(TrainConfig)))


@functools.lru_cache(maxsize=8)
def _programs(config: TrainConfig):
    mesh = mesh_for(config.num_devices) if config.num_devices != 1 else None
    parallel = mesh is not None and mesh.size > 1
    trainer = Trainer(config, batch_sharding=batch_sharding(mesh) if parallel else None)
    init, chunk = trainer.init, trainer.run_chunk
    seeds = config.num_seeds > 1
    if seeds:
        init, chunk = jax.vmap(init), jax.vmap(chunk, in_axes=(0, None))
    if not parallel:
        return trainer, jax.jit(init), jax.jit(chunk, static_argnums=1, donate_argnums=0), None
    shard = state_shardings(jax.eval_shape(init, _keys(config)), mesh, seeds)
    whole = NamedSharding(mesh, PartitionSpec())
    chunk_fn = jax.jit(chunk, static_argnums=1, donate_argnums=0, out_shardings=(shard, whole))
    return trainer, jax.jit(init, out_shardings=shard), chunk_fn, shard


def _keys(config: TrainConfig):
    n = config.num_seeds
    return jax.random.split(jax.random.PRNGKey(config.seed), n) if n > 1 else jax.random.PRNGKey(config.seed)


def _uncommitted(tree):
    """Restored arrays come committed to a device and fresh ones do not, which would compile the chunk
    program a second time: the same values as uncommitted arrays, like a fresh run's."""
    return jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), tree)


_DISTRIBUTED = []


def _distributed_started() -> bool:
    """jax.distributed.initialize() runs once per process, before anything touches a device."""
    started = bool(_DISTRIBUTED)
    _DISTRIBUTED.append(True)
    return started


class RunLock:
    """An exclusive lock on a run directory (``.lock``, holding host and pid), so that a second
    process cannot train into it at the same time. It is an ``flock``: the OS releases it when the
    holder exits, crashed or not, so a lock file left behind by a dead process is never in force."""

    def __init__(self, run_dir: str | Path):
        self.path = Path(run_dir) / ".lock"
        self._fd: int | None = None

    def acquire(self) -> RunLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = self.path.read_text().strip() or "another process"
            os.close(fd)
            raise CheckpointError(
                f"{self.path.parent} is in use by {holder}; wait for it or pick another --run-dir"
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, f"pid {os.getpid()} on host {socket.gethostname()}".encode())
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


class Run:
    """The host loop: jitted chunks, progress bar, TensorBoard, checkpoints, resume."""

    def __init__(self, config: TrainConfig):
        config.validate()
        config.check_trainable()
        if config.distributed and not _distributed_started():
            jax.distributed.initialize()
        if config.num_devices > len(jax.devices()):
            raise ConfigError(f"num_devices {config.num_devices} > the {len(jax.devices())} devices jax sees")
        self.config = config
        self._clock = time.time  # the time limit's clock (a test runs the loop on a fake one)
        # init_from is read and checked before anything is written or compiled (a resumed run has its own
        # weights).
        self._weights = initial_weights(config) if config.init_from and not config.resume else None
        self.lock = RunLock(config.run_dir)
        self.lock.acquire().release()  # refuse a directory in use before anything compiles
        self.ckpt = Checkpointer(config.run_dir)
        try:
            start = self.ckpt.latest_step()
            if config.resume:
                if start is None:
                    raise CheckpointError(f"--resume: no checkpoint in {config.run_dir}")
                check_resumable(read_config(config.run_dir), config)
            elif start is not None:
                raise CheckpointError(
                    f"{config.run_dir} already holds checkpoints (latest {start}); pass --resume or another --run-dir"
                )
        finally:
            self.ckpt.close()  # no orbax threads left running while nothing is saved
        self.start = start or 0
        self.trainer, self._init, self._chunk, self._shardings = programs(config)
        self._keys = _keys(config)

    def initial_state(self):
        if self.config.resume:
            ts = self.ckpt.restore_state(jax.eval_shape(self._init, self._keys), self.start)
            return _uncommitted(ts) if self._shardings is None else jax.device_put(ts, self._shardings)
        self.ckpt.write_config(self.config)
        ts = self._init(self._keys)
        if self._weights is None:
            return ts
        ts = ts.replace(**_uncommitted(self._weights))  # init_from's restored weights
        return ts if self._shardings is None else jax.device_put(ts, self._shardings)

    def __call__(self) -> dict:
        self.lock.acquire()
        try:
            return self._train()
        finally:
            self.ckpt.close()
            self.lock.release()

    def _prior_history(self) -> list[dict]:
        """A resumed run's history up to the checkpoint it resumes from (later entries are dropped:
        the resumed run recomputes them)."""
        path = Path(self.config.run_dir, "history.json")
        if not self.config.resume or not path.is_file():
            return []
        return [h for h in json.loads(path.read_text()) if h.get("iteration", 0) <= self.start]

    def _prior_wall_clock(self) -> float:
        """The wall clock of the run this one resumes, where its summary ended at the step resumed from
        (0 for a fresh run, or one resumed from an earlier checkpoint than its summary's last)."""
        path = Path(self.config.run_dir, "summary.json")
        if not self.config.resume or not path.is_file():
            return 0.0
        prior = json.loads(path.read_text())
        return float(prior.get("wall_clock_s", 0.0)) if prior.get("iterations") == self.start else 0.0

    def _stop(self, reason: str) -> NoReturn:
        """End a run that went wrong in its last chunk, which is not checkpointed: one line, exit status 1."""
        print(
            f"error: {reason}; stopped. The last good checkpoint ({self.ckpt.latest_step()}) is kept.",
            file=sys.stderr,
        )
        raise SystemExit(1)

    def _train(self) -> dict:
        cfg = self.config
        ts = self.initial_state()
        writer = self._writer()
        bar = self._bar()
        steps_per_it = cfg.ppo.num_envs * cfg.ppo.num_steps * cfg.num_seeds
        it, history, last = self.start, self._prior_history(), {}
        history_path = Path(cfg.run_dir, "history.json")
        t_start = self._clock()
        s_per_it = float("inf")  # the fastest chunk so far, per iteration (the first one also compiles)
        while it < cfg.num_iterations:
            # Chunks stay aligned to multiples of log_every, so a resumed run replays the same programs.
            n = min(cfg.log_every - it % cfg.log_every, cfg.num_iterations - it)
            t0 = self._clock()
            ts_new, metrics = self._chunk(ts, n)
            metrics = jax.device_get(metrics)
            dt = self._clock() - t0
            s_per_it = min(s_per_it, dt / n)
            bad = [k for k in FINITE_CHECK if k in metrics and not np.all(np.isfinite(metrics[k]))]
            if bad:
                self._stop(f"non-finite {bad} in iterations {it}..{it + n}")
            ts, it = ts_new, it + n
            last = chunk_summary(metrics, cfg.num_seeds)
            metrics = _per_iteration(metrics, cfg.num_seeds)
            last["perf/steps_per_second"] = steps_per_it * n / dt
            last["iteration"] = it
            history.append(last)
            history_path.write_text(json.dumps(history))  # each chunk: a killed run keeps its curve
            reward = last.get("reward/total", 0.0)
            if cfg.max_reward_per_step and not abs(reward) <= cfg.max_reward_per_step:
                self._stop(
                    f"the mean reward per step reached {reward:.3g} in iterations {it - n}..{it} (beyond "
                    f"max_reward_per_step {cfg.max_reward_per_step:g}): the run has diverged "
                    "(its curve is in history.json)"
                )
            self._log(writer, metrics, it - n, last)
            if bar is not None:
                bar.update(n)
                bar.set_postfix(
                    {k: f"{last.get(m, float('nan')):.3g}" for k, m in KEY_METRICS.items()}
                    | {"sps": f"{last['perf/steps_per_second']:.3g}"}
                )
            if cfg.checkpoint_every and (it % max(cfg.checkpoint_every, 1) < n or it == cfg.num_iterations):
                self.ckpt.save(it, ts)
            # Stop before a chunk that would end past the limit (a chunk runs uninterrupted: one started
            # near the limit would overrun it by its whole length, past a caller's hard timeout).
            n_next = min(cfg.log_every - it % cfg.log_every, cfg.num_iterations - it)
            next_end = self._clock() - t_start + s_per_it * n_next
            if cfg.time_limit_s and it < cfg.num_iterations and next_end > cfg.time_limit_s:
                print(
                    f"time limit {cfg.time_limit_s:.0f} s reached at iteration {it} "
                    f"(the next {n_next} iterations would end past it)",
                    file=sys.stderr,
                )
                break
        if self.ckpt.latest_step() != it:
            self.ckpt.save(it, ts)
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()
        # A run resumed where it ended counts its earlier wall clock too (this run's own: wall_clock_s_this_run).
        this_run = self._clock() - t_start
        summary = {"wall_clock_s": self._prior_wall_clock() + this_run, "iterations": it, "final": last}
        summary["wall_clock_s_this_run"] = this_run
        if history:
            summary["steps_per_second_median"] = float(
                np.median([h["perf/steps_per_second"] for h in history[1:] or history])
            )
        Path(cfg.run_dir, "summary.json").write_text(json.dumps(summary, indent=2))
        history_path.write_text(json.dumps(history))  # also prunes a resumed run's stale entries if no chunk ran
        return summary

    def _writer(self):
        if not self.config.tensorboard:
            return None
        from tensorboardX import SummaryWriter

        return SummaryWriter(str(Path(self.config.run_dir, "tb")))

    def _bar(self):
        if not self.config.progress:
            return None
        from tqdm import tqdm

        return tqdm(total=self.config.num_iterations, initial=self.start, desc="train", unit="it")

    @staticmethod
    def _log(writer, metrics, first_it, last):
        if writer is None:
            return
        for k, v in metrics.items():
            for i, x in enumerate(np.asarray(v).reshape(len(np.asarray(v)), -1).mean(-1)):
                writer.add_scalar(k, float(x), first_it + i + 1)
        writer.add_scalar("perf/steps_per_second", last["perf/steps_per_second"], last["iteration"])


def print_summary(summary: dict) -> None:
    f = summary["final"]
    rows = [("iterations", summary["iterations"]), ("wall clock (s)", f"{summary['wall_clock_s']:.1f}")]
    rows.append(("steps/s (median chunk)", f"{summary.get('steps_per_second_median', float('nan')):.4g}"))
    no_episodes = f.get("episode/count", 1.0) == 0
    for name, key in KEY_METRICS.items():
        if key in f:
            none_ended = no_episodes and key.startswith("episode/")
            value = "no episode ended in the last chunk" if none_ended else f"{f[key]:.4g}"
            rows.append((f"{name} ({key})", value))
    for key in ("model/velocity_rmse", "model/dynamics_loss", "model/bc_error"):
        if key in f:
            rows.append((key, f"{f[key]:.4g}"))
    width = max(len(r[0]) for r in rows)
    print("\n".join(f"{a:<{width}}  {b}" for a, b in rows))


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        config = parse_args(argv)
        config.validate()
        run = Run(config)
        summary = run()
    except (ConfigError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print_summary(summary)
    print(f"run directory: {config.run_dir}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
