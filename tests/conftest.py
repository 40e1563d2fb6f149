"""Shared fixtures: MJX compiles slowly on CPU, so each jitted env function is built once per session."""

from __future__ import annotations

import os
import tarfile
from pathlib import Path

import jax
import pytest

from piploco.config import EnvConfig, RandomizationConfig, TerrainConfig
from piploco.env import Go1Env

NUM = 4

FAST_COMPILE = "--xla_backend_optimization_level=0"
"""XLA_FLAGS for the child processes (scripts, notebook kernels) whose programs run a handful of steps:
there LLVM's optimizations cost more compile time than they save (test_parallel 102 -> 73 s, the
notebooks 165 -> 131 s on a 2-core AMD EPYC). Not for this process: the learning test's training
runs twice as long unoptimized."""


def fast_compile_env(**extra: str) -> dict[str, str]:
    """os.environ for a child process with `FAST_COMPILE` added to its XLA_FLAGS, plus ``extra``."""
    flags = " ".join(f for f in (os.environ.get("XLA_FLAGS", ""), FAST_COMPILE, extra.pop("XLA_FLAGS", "")) if f)
    return dict(os.environ, **extra, XLA_FLAGS=flags)


def pytest_configure(config):
    config.addinivalue_line("markers", "gpu: needs a GPU (skipped on CPU)")


# The longest files first: pytest-xdist (`-n 2 --dist loadfile`, pyproject's addopts) hands whole files
# to its two workers in this order, so the long ones do not start last and finish alone.
FIRST = ("test_training.py", "test_notebooks.py", "test_parallel.py", "test_shared_policy.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(FIRST)))  # stable: the order within a file is kept
    if jax.default_backend() != "gpu":
        skip = pytest.mark.skip(reason="GPU-scale check; no GPU here")
        for item in items:
            if "gpu" in item.keywords:
                item.add_marker(skip)


class Jitted:
    def __init__(self, env: Go1Env):
        self.env = env
        self.reset = jax.jit(jax.vmap(env.reset))
        self.step = jax.jit(jax.vmap(env.step))

    def fresh(self, seed: int = 0, n: int = NUM):
        return self.reset(jax.random.split(jax.random.PRNGKey(seed), n))


@pytest.fixture(scope="session")
def nominal():
    """Flat ground, no randomization, no noise: the physics-sanity env."""
    cfg = EnvConfig(
        terrain=TerrainConfig(kind="flat"), randomization=RandomizationConfig(enabled=False), noise_level="none"
    )
    return Jitted(Go1Env(cfg))


@pytest.fixture(scope="session")
def randomized():
    """Flat ground with every randomization and perturbation on (the training setting)."""
    return Jitted(Go1Env(EnvConfig(terrain=TerrainConfig(kind="flat"))))


@pytest.fixture(scope="session")
def small_mixed_env():
    """A small mixed-terrain map (3 levels x 5 types of 4 m tiles); nothing jitted."""
    tc = TerrainConfig(kind="mixed", num_rows=3, num_cols=5, tile_size=4.0, border=1.0, max_init_level=1)
    return Go1Env(EnvConfig(terrain=tc))


SHARED = Path(os.environ.get("PIPLOCO_SHARED", Path(__file__).resolve().parents[2] / "shared"))
SHARED_POLICY = SHARED / "policies" / "nlm_paper_840it.tgz"


@pytest.fixture(scope="session")
def shared_run(tmp_path_factory):
    """The shared run directory trained on a GPU (paper preset, 840 iterations), unpacked."""
    if not SHARED_POLICY.is_file():
        pytest.skip(f"no shared checkpoint at {SHARED_POLICY}")
    root = tmp_path_factory.mktemp("shared")
    with tarfile.open(SHARED_POLICY) as tar:
        tar.extractall(root, filter="data")
    return root / "nlm"
