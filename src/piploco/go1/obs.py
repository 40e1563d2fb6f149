"""The proprioceptive observation o_t, defined once: order, sizes, scales, noise and slices.

HIMLoco's order and scales (legged_robot.py, ``compute_observations``): the command, the base angular
velocity (optional: without it o_t is the paper's 42-dim list), the projected gravity, the joint angles
minus the nominal pose, the joint velocities and the last action. The env builds o_t with
`ObsLayout.build`, adds `ObsLayout.noise`; the planner, deploy, evaluate and the tests read and write
it through the slices.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from piploco.go1 import constants as C

CMD_SCALE = (2.0, 2.0, 0.25)
"""Command (vx, vy, wz) scales in o_t."""
LIN_VEL_SCALE = 2.0
"""Base linear velocity scale (the privileged observation; o_t has none)."""
CLIP = 100.0
"""o_t is clipped to +-CLIP."""

# (name, size, scale, noise half-width in scaled units at noise level 1 "medium"); scale None: per-term.
_TERMS = (
    ("command", 3, None, 0.0),
    ("ang_vel", 3, 0.25, 0.05),
    ("gravity", 3, 1.0, 0.05),
    ("dof_pos", 12, 1.0, 0.01),
    ("dof_vel", 12, 0.05, 0.075),
    ("last_action", 12, 1.0, 0.0),
)


@dataclass(frozen=True)
class ObsLayout:
    """Where each term sits in o_t and how it is scaled; ``use_ang_vel=False`` drops the angular velocity."""

    use_ang_vel: bool = True

    @property
    def terms(self) -> tuple[str, ...]:
        return tuple(name for name, *_ in _TERMS if self.use_ang_vel or name != "ang_vel")

    @property
    def size(self) -> int:
        return sum(n for name, n, *_ in _TERMS if name in self.terms)

    def slice(self, term: str) -> slice:
        start = 0
        for name, n, *_ in _TERMS:
            if name not in self.terms:
                continue
            if name == term:
                return slice(start, start + n)
            start += n
        raise KeyError(f"o_t has no term {term!r} (terms: {', '.join(self.terms)})")

    command = property(lambda self: self.slice("command"))
    ang_vel = property(lambda self: self.slice("ang_vel"))
    gravity = property(lambda self: self.slice("gravity"))
    dof_pos = property(lambda self: self.slice("dof_pos"))
    dof_vel = property(lambda self: self.slice("dof_vel"))
    last_action = property(lambda self: self.slice("last_action"))

    def scale(self, term: str) -> float:
        return dict((name, s) for name, _, s, _ in _TERMS)[term]

    def build(self, command, ang_vel, gravity, q, qd, last_action) -> jax.Array:
        """o_t without noise from the robot's state (body-frame angular velocity, joint angles q)."""
        parts = {
            "command": command * jnp.asarray(CMD_SCALE),
            "ang_vel": ang_vel * self.scale("ang_vel"),
            "gravity": gravity * self.scale("gravity"),
            "dof_pos": (q - C.NOMINAL_Q) * self.scale("dof_pos"),
            "dof_vel": qd * self.scale("dof_vel"),
            "last_action": last_action * self.scale("last_action"),
        }
        return jnp.clip(jnp.concatenate([parts[t] for t in self.terms]), -CLIP, CLIP)

    def noise(self) -> np.ndarray:
        """Per-element uniform noise half-width of o_t at noise level 1."""
        return np.concatenate([np.full(n, a, np.float32) for name, n, _, a in _TERMS if name in self.terms])

    def set_command(self, obs: jax.Array, nu: jax.Array) -> jax.Array:
        """o_t with the command nu (unscaled vx, vy, wz) written in."""
        return jnp.asarray(obs).at[..., self.command].set(nu * jnp.asarray(CMD_SCALE))

    def set_last_action(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        return jnp.asarray(obs).at[..., self.last_action].set(action)

    def joint_angles(self, obs: jax.Array) -> jax.Array:
        """q from o_t."""
        return obs[..., self.dof_pos] / self.scale("dof_pos") + jnp.asarray(C.NOMINAL_Q)

    def joint_velocities(self, obs: jax.Array) -> jax.Array:
        """qd from o_t."""
        return obs[..., self.dof_vel] / self.scale("dof_vel")


def roll_pitch(gravity: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(roll, pitch) in rad from the projected gravity [..., 3] (base frame)."""
    return jnp.arctan2(gravity[..., 1], -gravity[..., 2]), jnp.arctan2(gravity[..., 0], -gravity[..., 2])
