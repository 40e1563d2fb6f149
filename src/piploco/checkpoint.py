"""Orbax checkpoints of the whole training state, the run's config as JSON, and a policy loader.

A run directory holds ``config.json`` and ``checkpoints/<iteration>/`` with two items: ``state``
(the whole `TrainState`: params, optimizer states, normalizers, env state with curriculum, keys,
iteration) and ``policy`` (params and normalizers only, enough to act).
"""

from __future__ import annotations

import dataclasses
import json
import typing
from pathlib import Path

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp

from piploco.config import TrainConfig, resumable_names, run_path
from piploco.policy import Policy
from piploco.trainer import Trainer


class CheckpointError(RuntimeError):
    """A checkpoint or run directory cannot be used; the message is one line."""


def config_to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def config_from_dict(cls, data: dict):
    """Rebuild a (nested) frozen config dataclass from ``config_to_dict`` output."""
    hints = typing.get_type_hints(cls)
    kwargs = {}
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise CheckpointError(f"config has unknown fields for {cls.__name__}: {sorted(unknown)}")
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        value, hint = data[f.name], hints[f.name]
        if dataclasses.is_dataclass(hint):
            value = config_from_dict(hint, value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[f.name] = value
    return cls(**kwargs)


def read_config(run_dir: str | Path) -> TrainConfig:
    path = run_path(run_dir) / "config.json"
    if not path.is_file():
        raise CheckpointError(f"no config.json in {run_dir}: not a piploco run directory")
    try:
        saved = json.loads(path.read_text())
        if isinstance(saved.get("env"), dict):
            # Runs written before env.barrier_bounds existed trained with the URDF bounds.
            saved["env"].setdefault("barrier_bounds", "urdf")
            # Runs written before session 54 trained with the barrier's pure exponentials (the default).
            saved["env"].setdefault("barrier_relax", float("inf"))
            # Runs written before session 52 scored every episode since the last curriculum check and
            # started every first episode at step 0.
            saved["env"].setdefault("random_initial_step", False)
            # Runs written before session 62 read the scan and base height bilinearly.
            if isinstance(saved["env"].get("terrain"), dict):
                saved["env"]["terrain"].setdefault("height_sampling", "bilinear")
            if isinstance(saved["env"].get("commands"), dict):
                saved["env"]["commands"].setdefault("curriculum_sample", "window")
            # Runs written before session 62 gave the critic the clean o_t and heights, the force x 0.1.
            saved["env"].setdefault("critic_obs", "clean")
            # Runs written before session 61 timed kicks and pushes by each robot's episode steps.
            if isinstance(saved["env"].get("randomization"), dict):
                saved["env"]["randomization"].setdefault("perturbation", "episode")
        return config_from_dict(TrainConfig, saved)
    except (json.JSONDecodeError, TypeError, AttributeError) as e:
        raise CheckpointError(f"unreadable {path}: {e}") from None


def check_resumable(saved: TrainConfig, current: TrainConfig) -> None:
    a, b = config_to_dict(saved), config_to_dict(current)
    resumable = resumable_names(TrainConfig)
    diff = [k for k in a if k not in resumable and a[k] != b.get(k)]
    if diff:
        raise CheckpointError(f"cannot resume: config differs from the checkpoint's in {diff}")


def _pack(tree) -> dict:
    """Leaves by index, without zero-size arrays (orbax cannot save those; mjx.Data has some)."""
    return {str(i): x for i, x in enumerate(jax.tree.leaves(tree)) if x.size > 0}


def _unpack(abstract, packed: dict):
    leaves, treedef = jax.tree.flatten(abstract)
    out = [packed[str(i)] if x.size > 0 else jnp.zeros(x.shape, x.dtype) for i, x in enumerate(leaves)]
    return jax.tree.unflatten(treedef, out)


def _restore_target(abstract) -> dict:
    """The packed restore target, each leaf placed on this machine's first device.

    Without a sharding orbax takes the one saved in the checkpoint, and a checkpoint written on a
    GPU then fails to restore on a CPU ("topology mismatch"): training and deployment hosts differ.
    """
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    return {
        k: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(x, "sharding", None) or device)
        for k, x in _pack(abstract).items()
    }


class Checkpointer:
    """Saves and restores `TrainState`s of one run directory."""

    def __init__(self, run_dir: str | Path, max_to_keep: int = 3):
        self.run_dir = run_path(run_dir).absolute()
        self.max_to_keep = max_to_keep
        self._manager = None

    @property
    def manager(self) -> ocp.CheckpointManager:
        """Opened on first use; `close` joins its background threads (a later use reopens it)."""
        if self._manager is None:
            self._manager = ocp.CheckpointManager(
                self.run_dir / "checkpoints",
                options=ocp.CheckpointManagerOptions(max_to_keep=self.max_to_keep, create=True),
            )
        return self._manager

    def close(self) -> None:
        if self._manager is not None:
            self._manager.close()
            self._manager = None

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def write_config(self, config: TrainConfig) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / "config.json").write_text(json.dumps(config_to_dict(config), indent=2))

    def save(self, step: int, ts) -> None:
        policy = {"params": ts.params, "norm_state": ts.norm_state, "norm_priv": ts.norm_priv}
        self.manager.save(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(_pack(ts)), policy=ocp.args.StandardSave(_pack(policy))
            ),
        )
        self.manager.wait_until_finished()

    def _restore(self, item: str, abstract, step: int | None, what: str):
        step = self.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no checkpoint in {self.run_dir / 'checkpoints'}")
        try:
            target = ocp.args.StandardRestore(_restore_target(abstract))
            out = self.manager.restore(step, args=ocp.args.Composite(**{item: target}))
            return _unpack(abstract, out[item])
        except Exception as e:  # orbax raises many types; report one line
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise CheckpointError(f"checkpoint {step} in {self.run_dir} {what}: {msg}") from None

    def restore_state(self, abstract_state, step: int | None = None):
        return self._restore(
            "state", abstract_state, step, "does not match this config or this piploco version's training state"
        )

    def restore_policy(self, abstract_policy, step: int | None = None):
        return self._restore("policy", abstract_policy, step, "is unreadable or mismatched")


def _seeds(config: TrainConfig):
    n = config.num_seeds
    return (jax.random.split(jax.random.PRNGKey(0), n), True) if n > 1 else (jax.random.PRNGKey(0), False)


def restore_abstract(trainer: Trainer, config: TrainConfig | None = None):
    """The abstract `TrainState` of a run (stacked over seeds when it trains several)."""
    keys, many = _seeds(config or trainer.config)
    return jax.eval_shape(jax.vmap(trainer.init) if many else trainer.init, keys)


def load_policy(run_dir: str | Path, config_overrides=None, seed_index: int = 0) -> tuple[Policy, dict]:
    """(policy, weights) from a run directory alone; ``policy.make_act(**weights)`` acts.

    ``policy.config`` is the run's config after ``config_overrides(config) -> config``, which may change
    the env (e.g. evaluation terrain) but not shapes. A run of several seeds gives the weights of seed
    ``seed_index``. Builds no trainer, env or optimizer: only the acting networks and their weights.
    """
    config = read_config(run_dir)
    if config_overrides is not None:
        config = config_overrides(config)
    config.validate()
    if not 0 <= seed_index < config.num_seeds:
        n = config.num_seeds
        raise CheckpointError(f"seed_index {seed_index} out of range: the run trained {n} seed{'s' * (n > 1)}")
    policy = Policy.for_go1(config)
    weights = _restore_weights(run_dir, _weight_shapes(policy), config.num_seeds)
    if config.num_seeds > 1:
        weights = jax.tree.map(lambda x: x[seed_index], weights)
    return policy, weights


def initial_weights(config: TrainConfig) -> dict:
    """The weights a run with ``init_from`` starts from: that run's latest ``policy`` item (actor-critic and
    internal-model parameters, observation normalizers), stacked over this run's seeds where it trains
    several (each seed its own where the source trained as many, else the source's one for all). Raises a
    one-line `CheckpointError` where the source is no run, has no checkpoint or its networks differ."""
    src = config.init_from
    source = read_config(src)
    if source.num_seeds not in (1, config.num_seeds):
        raise CheckpointError(
            f"init_from {src} trained {source.num_seeds} seeds: start 1 or {source.num_seeds} from it, "
            f"not {config.num_seeds}"
        )
    shapes = [_weight_shapes(Policy.for_go1(c)) for c in (config, source)]
    (mine, tree_a), (theirs, tree_b) = (jax.tree_util.tree_flatten_with_path(x) for x in shapes)
    if tree_a != tree_b:
        raise CheckpointError(f"init_from {src}: its networks differ from this run's (another variant or layers)")
    for (path, a), (_, b) in zip(mine, theirs):
        if a.shape != b.shape:
            raise CheckpointError(
                f"init_from {src}: its networks differ from this run's "
                f"({jax.tree_util.keystr(path)} is {b.shape} there, {a.shape} here)"
            )
    weights = _restore_weights(src, shapes[1], source.num_seeds)
    if config.num_seeds > 1 and source.num_seeds == 1:
        weights = jax.tree.map(lambda x: jnp.broadcast_to(x, (config.num_seeds, *x.shape)), weights)
    return weights


def _weight_shapes(policy: Policy):
    """The abstract ``policy`` item (params and normalizers) of one seed of ``policy``."""
    return jax.eval_shape(lambda k: _policy_of(policy.init(k)), jax.random.PRNGKey(0))


def _restore_weights(run_dir, shapes, num_seeds: int) -> dict:
    """A run's latest ``policy`` item, one seed's ``shapes`` stacked over its ``num_seeds`` where it has several."""
    if num_seeds > 1:
        shapes = jax.tree.map(lambda s: jax.ShapeDtypeStruct((num_seeds, *s.shape), s.dtype), shapes)
    with Checkpointer(run_dir) as ckpt:
        return ckpt.restore_policy(shapes)


def _policy_of(p):
    return {"params": p[0], "norm_state": p[1], "norm_priv": p[2]}
