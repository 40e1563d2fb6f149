"""Data-parallel training over the devices of one host, or of several, on `jax.sharding`.

The robots (every env-batched leaf of `TrainState.env_state`) are split over a 1-D mesh
``("data",)`` of ``num_devices`` devices; parameters, optimizer states, normalizers, keys and
the learning rate are replicated. The jitted programs are the single-device ones: XLA's SPMD
partitioner runs each device's share of the rollout and inserts the all-reduces that the
mean losses need, so a run gives the same numbers on 1 or N devices up to float summation order.
Several hosts: ``--distributed`` calls ``jax.distributed.initialize()`` (coordinator, process
count and id from its usual environment variables), after which ``jax.devices()`` spans them all.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def mesh_for(num_devices: int) -> Mesh:
    devices = jax.devices()
    n = len(devices) if num_devices == 0 else num_devices
    if n > len(devices):
        raise ValueError(f"num_devices {n} > the {len(devices)} devices jax sees")
    return Mesh(np.asarray(devices[:n]), ("data",))


def state_shardings(abstract_state, mesh: Mesh, seeds: bool = False):
    """Shardings for a `TrainState`: env_state split on its robot axis, everything else replicated."""
    robot = PartitionSpec(None, "data") if seeds else PartitionSpec("data")
    split, whole = NamedSharding(mesh, robot), NamedSharding(mesh, PartitionSpec())
    env = jax.tree.map(lambda x: split if x.ndim >= (2 if seeds else 1) else whole, abstract_state.env_state)
    rest = jax.tree.map(lambda _: whole, abstract_state.replace(env_state=None))
    return rest.replace(env_state=env)


def batch_sharding(mesh: Mesh, seeds: bool = False) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec(None, "data") if seeds else PartitionSpec("data"))
