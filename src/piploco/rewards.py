"""Reward terms: one small pure function per term, summed with `RewardScales` of the same names.

Each function takes a `StepQuantities` (what the env measured this policy step) and returns a
scalar for one robot. The env logs ``scale * term * dt`` of each as ``reward/<name>``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from piploco.go1.constants import BARRIER_DATA_BOUNDS, JOINT_RANGE, NOMINAL_Q

BARRIER_A = 0.1269
BARRIER_B = 11.0
# Bounds of the joint deviation from nominal, l < q - q_nom < h: the URDF ranges, or ranges fitted from
# a trained policy's walking data as the barrier paper's code does (go1/barrier_bounds.json).
BARRIER_BOUNDS = {
    "urdf": (JOINT_RANGE[:, 0] - NOMINAL_Q, JOINT_RANGE[:, 1] - NOMINAL_Q),
    "data": BARRIER_DATA_BOUNDS,
}


@struct.dataclass
class StepQuantities:
    """Per-robot quantities after a policy step (base frame unless said otherwise)."""

    command: jax.Array  # [3] vx, vy, wz
    lin_vel: jax.Array  # [3]
    ang_vel: jax.Array  # [3]
    gravity: jax.Array  # [3] projected gravity
    q: jax.Array  # [12]
    qd: jax.Array  # [12]
    last_qd: jax.Array  # [12]
    tau: jax.Array  # [12]
    action: jax.Array  # [12]
    last_action: jax.Array  # [12]
    last_last_action: jax.Array  # [12]
    base_height: jax.Array  # [] above the mean terrain height under the trunk
    feet_pos_b: jax.Array  # [4, 3] foot positions in the base frame (relative to the base)
    feet_vel_b: jax.Array  # [4, 3] foot velocities relative to the base's, in the base frame
    collisions: jax.Array  # [] number of thigh/calf terrain contacts
    fell: jax.Array  # [] 1.0 when this step ends the episode by a fall (not a time-out)
    dt: float = struct.field(pytree_node=False, default=0.02)
    barrier_bounds: str = struct.field(pytree_node=False, default="urdf")  # a key of BARRIER_BOUNDS
    barrier_relax: float = struct.field(pytree_node=False, default=float("inf"))  # see relaxed_exp


TRACKING_SIGMA = 0.25


def tracking_kernel(command: jax.Array, velocity: jax.Array) -> jax.Array:
    """HIMLoco's tracking kernel exp(-|command - velocity|^2 / sigma) over the last axis.

    The env's two tracking rewards and the planner's command governor both use it.
    """
    return jnp.exp(-jnp.sum(jnp.square(command - velocity), -1) / TRACKING_SIGMA)


def _reward_tracking_lin_vel(s: StepQuantities) -> jax.Array:
    return tracking_kernel(s.command[:2], s.lin_vel[:2])


def _reward_tracking_ang_vel(s: StepQuantities) -> jax.Array:
    return tracking_kernel(s.command[2:], s.ang_vel[2:])


def _reward_lin_vel_z(s: StepQuantities) -> jax.Array:
    return jnp.square(s.lin_vel[2])


def _reward_ang_vel_xy(s: StepQuantities) -> jax.Array:
    return jnp.sum(jnp.square(s.ang_vel[:2]))


def _reward_orientation(s: StepQuantities) -> jax.Array:
    return jnp.sum(jnp.square(s.gravity[:2]))


def _reward_dof_acc(s: StepQuantities) -> jax.Array:
    return jnp.sum(jnp.square((s.qd - s.last_qd) / s.dt))


def _reward_joint_power(s: StepQuantities) -> jax.Array:
    return jnp.sum(jnp.abs(s.qd) * jnp.abs(s.tau))


def _reward_base_height(s: StepQuantities) -> jax.Array:
    return jnp.square(s.base_height - 0.30)


def _reward_foot_clearance(s: StepQuantities) -> jax.Array:
    height_err = jnp.square(s.feet_pos_b[:, 2] + 0.20)
    speed = jnp.linalg.norm(s.feet_vel_b[:, :2], axis=-1)
    return jnp.sum(height_err * speed)


def _reward_action_rate(s: StepQuantities) -> jax.Array:
    return jnp.sum(jnp.square(s.action - s.last_action))


def _reward_smoothness(s: StepQuantities) -> jax.Array:
    return jnp.sum(jnp.square(s.action - 2 * s.last_action + s.last_last_action))


def relaxed_exp(x: jax.Array, relax: float = float("inf")) -> tuple[jax.Array, jax.Array]:
    """(e^x, its derivative), continued linearly past x = ``relax``: e^r (1 + x - r) and e^r there.

    The barrier's exponentials are e^{B d}, d a joint's distance past a bound; unrelaxed, a joint 3 rad
    past (the thighs' URDF ranges end 2.6-3.5 rad past their data bounds) gives e^33 ~ 2e14, one robot's
    step outweighs all others' and the value function and reward model diverge (docs/env.md, "Barrier
    reward"). ``relax = inf`` is the paper's."""
    if relax == float("inf"):
        e = jnp.exp(x)
        return e, e
    er = jnp.exp(relax)
    e = jnp.exp(jnp.minimum(x, relax))
    return jnp.where(x <= relax, e, er * (1.0 + x - relax)), e


def _barrier_exponents(dq: jax.Array, bounds: str) -> tuple[jax.Array, jax.Array]:
    """The exponents B (q - h) and B (l - q) of the barrier's two exponentials per joint, q the deviation
    from nominal (B d, d the distance past a bound; negative inside)."""
    low, high = BARRIER_BOUNDS[bounds]
    return BARRIER_B * (dq - high), BARRIER_B * (low - dq)


def barrier_phi(dq: jax.Array, bounds: str = "urdf", relax: float = float("inf")) -> jax.Array:
    """phi(q) = A (1 - e^{B (q - h)} - e^{B (l - q)}) per joint, q the deviation from nominal (the
    exponentials relaxed past ``relax``: `relaxed_exp`)."""
    x_up, x_down = _barrier_exponents(dq, bounds)
    return BARRIER_A * (1 - relaxed_exp(x_up, relax)[0] - relaxed_exp(x_down, relax)[0])


BARRIER_FAR = 5.0  # B d past which `env.barrier_relax = 5` would relax: 0.45 rad beyond a bound


def barrier_exponent(q: jax.Array, bounds: str) -> jax.Array:
    """The largest exponent B d of the barrier's exponentials over the joints (last axis) of joint
    positions ``q``: past ``env.barrier_relax`` the relaxation acts."""
    x_up, x_down = _barrier_exponents(q - NOMINAL_Q, bounds)
    return jnp.max(jnp.maximum(x_up, x_down), -1)


def _reward_barrier(s: StepQuantities) -> jax.Array:
    x_up, x_down = _barrier_exponents(s.q - NOMINAL_Q, s.barrier_bounds)
    (e_up, d_up), (e_down, d_down) = relaxed_exp(x_up, s.barrier_relax), relaxed_exp(x_down, s.barrier_relax)
    phi = BARRIER_A * (1 - e_up - e_down)
    dphi = BARRIER_A * BARRIER_B * (-d_up + d_down)
    return jnp.sum(phi + dphi * s.qd * 0.05)


def _reward_collision(s: StepQuantities) -> jax.Array:
    return s.collisions


def _reward_termination(s: StepQuantities) -> jax.Array:
    return s.fell


REWARD_FUNCTIONS = {
    name[len("_reward_") :]: fn for name, fn in globals().items() if name.startswith("_reward_") and callable(fn)
}


@jax.named_scope("rewards")
def compute_rewards(s: StepQuantities, scales) -> tuple[jax.Array, dict[str, jax.Array]]:
    """(total reward, {name: scale * term * dt}) for the nonzero scales of a `RewardScales`."""
    terms = {}
    for name in scales.names():
        scale = getattr(scales, name)
        if scale != 0.0:
            terms[name] = scale * REWARD_FUNCTIONS[name](s) * s.dt
    total = sum(terms.values()) if terms else jnp.zeros(())
    return total, terms
