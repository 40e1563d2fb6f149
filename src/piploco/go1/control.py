"""The Go1's low-level control and episode rules, written once for the MJX env and the MuJoCo-C sim2sim.

Each function is pure and array-module agnostic: NumPy inputs give NumPy results (the sim2sim loop),
JAX inputs (or tracers) give JAX results (the jitted env).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from piploco.go1 import constants as C

MAX_HEADING_YAW_RATE = 2.0
"""rad/s: the heading controller's clip (HIMLoco)."""
HEADING_GAIN = 0.5
"""The heading controller's proportional gain (HIMLoco)."""


def _xp(*arrays):
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def wrap_to_pi(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def pd_torque(target, q, qd, kp, kd, kp_factor=1.0, kd_factor=1.0, strength=1.0):
    """The actuator: PD towards the joint targets, gains and motor strength scaled by the randomized
    factors (1 = nominal), clipped to the Go1's torque limits."""
    tau = strength * (kp * kp_factor * (target - q) - kd * kd_factor * qd)
    return _xp(tau).clip(tau, -C.TORQUE_LIMIT, C.TORQUE_LIMIT)


def joint_targets(action, action_scale: float):
    """Joint position targets of a (clipped) policy action: the nominal pose plus the scaled action."""
    return C.NOMINAL_Q + action_scale * action


def heading_yaw_rate(heading, yaw):
    """The yaw-rate command that turns the base towards ``heading`` (heading-command mode)."""
    xp = _xp(heading, yaw)
    return xp.clip(HEADING_GAIN * wrap_to_pi(heading - yaw), -MAX_HEADING_YAW_RATE, MAX_HEADING_YAW_RATE)


def trunk_surface_points(spacing: float = 0.05) -> np.ndarray:
    """Points [P, 3] on the trunk collision box's six faces (trunk frame), at most ``spacing`` apart along
    each axis: the box's corners and edges included, so on flat ground its lowest point is among them."""
    axes = [np.linspace(-h, h, int(np.ceil(2 * h / spacing)) + 1) for h in C.TRUNK_BOX_HALF]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    on_face = np.any(np.isclose(np.abs(grid), np.array(C.TRUNK_BOX_HALF)), -1)
    return grid[on_face].astype(np.float32)


TRUNK_POINTS = trunk_surface_points()


def trunk_clearance(base_pos, rot, height_at):
    """The lowest height of the trunk box's surface points over the terrain below each (m; < 0: the
    trunk is in the ground). ``rot`` is the trunk's rotation matrix; ``height_at(xy [P, 2]) -> [P]``."""
    xp = _xp(base_pos, rot)
    p = base_pos + xp.asarray(TRUNK_POINTS) @ rot.T
    return xp.min(p[:, 2] - height_at(p[:, :2]))


def has_fallen(base_height, gravity_z, min_base_height: float, max_tilt_cos: float):
    """The fall test: the base below ``min_base_height`` above the ground, or tilted past
    arccos(``max_tilt_cos``) (``gravity_z``: the projected gravity's z, -1 upright)."""
    return (base_height < min_base_height) | (gravity_z > -max_tilt_cos)


def ended(cfg, base_pos, rot, base_height, height_at):
    """``cfg.termination``'s test (``cfg`` an EnvConfig) of a robot with its trunk at ``base_pos``, rotation
    ``rot``, ``base_height`` over the terrain (``height_at`` as for `trunk_clearance`): 'trunk', the trunk in
    the ground; 'height_tilt', `has_fallen` (the projected gravity's z is -rot[2, 2]). The env adds its
    trunk and hip contacts to 'height_tilt' with collision='full'."""
    if cfg.termination == "trunk":
        return trunk_clearance(base_pos, rot, height_at) < 0
    return has_fallen(base_height, -rot[2, 2], cfg.min_base_height, cfg.max_tilt_cos)


def push_history(history, obs, reset=False):
    """The observation history [M, obs], newest first, after ``obs``; on ``reset`` filled with it."""
    xp = _xp(history, obs, reset)
    return xp.where(reset, xp.broadcast_to(obs, history.shape), xp.concatenate([obs[None], history[:-1]]))
