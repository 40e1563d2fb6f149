"""The Go1 locomotion environment on MJX: pure ``reset(key)`` and ``step(state, action)`` for ONE robot.

Batch with ``jax.vmap`` at the call site. The class follows brax's ``Env`` interface
(``observation_size``, ``action_size``, ``reset``, ``step``; a state with ``pipeline_state``, ``obs``,
``reward``, ``done``, ``metrics``, ``info``) so brax's own PPO can train it; set
``EnvConfig.auto_reset=False`` for brax, whose wrapper resets, and wrap the env in
`piploco.wrappers.KeepFirstTask`. With ``auto_reset`` on (piploco's
trainer), a finished robot is reset inside ``step`` to a freshly drawn state, and
``info["truncation"]`` marks time-outs so that a trainer can bootstrap them.

Observations are a dict:

* ``state``: o_t [45] (or [42] without base angular velocity), noisy; its layout is `piploco.go1.obs`.
* ``history``: [M, 45] the last M noisy observations, newest first.
* ``privileged_state``: critic input: o_t, true base linear velocity * 2, external force, 187 terrain
  heights, friction, payload, CoM shift, foot contacts. Under ``EnvConfig.critic_obs='himloco'`` (the
  default, HIMLoco's) o_t carries the actor's noise sample, the heights their own noise and the force is
  in N; under 'clean' o_t and the heights are noise-free and the force x 0.1. ``clean_observation`` gives
  the noise-free o_t either way.
* ``velocity``: [3] the true base linear velocity (m/s, base frame), the velocity estimator's target.
"""

from __future__ import annotations

import contextlib
import io
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from piploco import small_linalg
from piploco import terrain as terrain_lib
from piploco.config import NOISE_LEVELS, EnvConfig
from piploco.go1 import constants as C
from piploco.go1 import control
from piploco.go1 import obs as obs_lib
from piploco.go1.model import go1_model
from piploco.rewards import BARRIER_FAR, StepQuantities, barrier_exponent, compute_rewards

# MJX prints "Failed to import warp: ..." and "Failed to import mujoco_warp: ..." on stdout when the
# optional Warp backend is not installed. Piploco uses MJX's JAX backend only, so exactly those two
# lines are dropped; anything else printed on import is passed on.
with contextlib.redirect_stdout(io.StringIO()) as _import_output:
    from mujoco import mjx
sys.stdout.write(
    "".join(
        line
        for line in _import_output.getvalue().splitlines(keepends=True)
        if not line.startswith(("Failed to import warp:", "Failed to import mujoco_warp:"))
    )
)


NUM_HEIGHTS = terrain_lib.SCAN_POINTS.shape[0]
PRIVILEGED_EXTRA = 3 + 3 + NUM_HEIGHTS + 1 + 1 + 3 + 4
HEIGHT_SCALE = 5.0  # HIMLoco's obs_scales.height_measurements
HEIGHT_NOISE_M = 0.1  # HIMLoco's noise_scales.height_measurements (m, at noise level 1)
CURRICULUM_STATS = 5  # TaskState.curriculum's columns


@struct.dataclass
class DomainParams:
    """Per-robot randomized physical parameters, drawn at every reset."""

    friction: jax.Array  # []
    payload: jax.Array  # [] kg added to the trunk
    com_shift: jax.Array  # [3] m
    kp_factor: jax.Array  # [12]
    kd_factor: jax.Array  # [12]
    motor_strength: jax.Array  # [12]
    delay: jax.Array  # [] int32 substeps of action delay, redrawn every policy step (`_perturb`)


@struct.dataclass
class TaskState:
    """What the task carries between policy steps for one robot."""

    key: jax.Array
    command: jax.Array  # [3] vx, vy, wz
    heading_target: jax.Array  # []
    vx_range: jax.Array  # [2] current command-curriculum range (the high-velocity group's)
    high_vel: jax.Array  # [] bool: in the curriculum's high-velocity group (kept across resets)
    last_action: jax.Array  # [12]
    last_last_action: jax.Array  # [12]
    last_qd: jax.Array  # [12]
    last_feet_pos: jax.Array  # [4, 3] world
    force: jax.Array  # [3] the base force (N): under 'himloco' perturbations the kick drawn on this step, in
    #                   the trunk's frame, to act on the next one (0 on other steps); under 'episode' the last
    #                   kick's, in the world frame
    step: jax.Array  # [] int32 policy steps in this episode
    clock: jax.Array  # [] int32 policy steps since the env started, the same for every robot and kept across
    #                   resets (HIMLoco's common_step_counter): what times 'himloco' kicks and pushes
    level: jax.Array  # [] int32 terrain row
    col: jax.Array  # [] int32 terrain column
    origin: jax.Array  # [3] spawn tile origin
    domain: DomainParams
    history: jax.Array  # [M, obs_size] newest first
    ep_return: jax.Array  # []
    ep_barrier: jax.Array  # [] this episode's sum of the barrier reward term
    ep_tracking: jax.Array  # [] this episode's sum of the tracking_lin_vel reward term
    curriculum: jax.Array  # [5] since the last curriculum check: finished episodes' tracking sums over
    #                        (max episode length x the term's maximum) and their count; policy steps;
    #                        the sum and count of the episodes that ended on a check's step (HIMLoco's sample)
    tracking_score: jax.Array  # [2] the last check's window mean score (low group, high-velocity group)
    check_sample: jax.Array  # [4] the last check's HIMLoco sample (episodes ending on its step): each
    #                          group's mean score, then each group's episode count (low, high)


@struct.dataclass
class EnvState:
    pipeline_state: mjx.Data
    obs: dict
    reward: jax.Array
    done: jax.Array
    task: TaskState
    metrics: dict = struct.field(default_factory=dict)
    info: dict = struct.field(default_factory=dict)


def quat_to_mat(q: jax.Array) -> jax.Array:
    """Rotation matrix [3, 3] of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def trunk_rotation(qpos: jax.Array) -> jax.Array:
    """Rotation matrix [3, 3] of the free joint's quaternion in ``qpos`` (normalized first)."""
    return quat_to_mat(qpos[3:7] / jnp.linalg.norm(qpos[3:7]))


def yaw_of(rot: jax.Array) -> jax.Array:
    return jnp.arctan2(rot[1, 0], rot[0, 0])


class Go1Env:
    """Unitree Go1 velocity-tracking on flat ground or HIMLoco's terrain curriculum."""

    def __init__(self, config: EnvConfig | None = None):
        config = config or EnvConfig()
        config.validate()
        self.config = config
        self.layout = obs_lib.ObsLayout(config.use_ang_vel)
        terrain_cfg = config.terrain
        if terrain_cfg.kind == "flat":
            self.terrain = terrain_lib.flat_terrain()
            heights = None
        else:
            if terrain_cfg.kind == "step_down":
                heights, origins, types = terrain_lib.step_down(
                    terrain_cfg.step_height, terrain_cfg.step_distance, terrain_cfg.horizontal_scale
                )
            else:
                heights, origins, types = terrain_lib.generate(
                    terrain_cfg.num_rows,
                    terrain_cfg.num_cols,
                    terrain_cfg.tile_size,
                    terrain_cfg.horizontal_scale,
                    terrain_cfg.border,
                    terrain_cfg.proportions,
                    terrain_cfg.seed,
                )
            self.terrain = terrain_lib.Terrain(
                heights=jnp.asarray(heights),
                origins=jnp.asarray(origins),
                col_types=jnp.asarray(types, jnp.int32),
                horizontal_scale=terrain_cfg.horizontal_scale,
                flat=False,
            )
        self.mj_model = go1_model(
            config.collision,
            heights=heights,
            horizontal_scale=terrain_cfg.horizontal_scale,
            timestep=config.physics_dt,
            solver_iterations=config.solver_iterations,
            ls_iterations=config.ls_iterations,
            frictionloss=config.joint_frictionloss,
            joint_limits=config.joint_limits,
        )
        self.mjx_model = mjx.put_model(self.mj_model)
        self._data0 = mjx.make_data(self.mjx_model)
        m = self.mj_model
        gid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
        self._trunk = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "trunk")
        self._feet = np.array([gid(f) for f in C.FOOT_GEOMS])
        self._terrain_geom = gid("terrain")
        body_of = m.geom_bodyid
        names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or "" for b in body_of]
        collide = (m.geom_contype > 0) & (np.arange(m.ngeom) != self._terrain_geom)
        is_foot = np.isin(np.arange(m.ngeom), self._feet)
        self._fatal_geoms = np.where(collide & np.array([n == "trunk" or n.endswith("hip") for n in names]))[0]
        self._penalty_geoms = np.where(collide & ~is_foot & np.array([n.endswith(("thigh", "calf")) for n in names]))[0]
        self._noise_scale = NOISE_LEVELS[config.noise_level]

    # ---- brax Env interface -------------------------------------------------------------------
    @property
    def action_size(self) -> int:
        return C.NUM_JOINTS

    @property
    def observation_size(self) -> dict[str, tuple[int, ...]]:
        n = self.config.obs_size
        return {
            "state": (n,),
            "history": (self.config.history_len, n),
            "privileged_state": (n + PRIVILEGED_EXTRA,),
            "velocity": (3,),
        }

    @property
    def dt(self) -> float:
        return self.config.dt

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def unwrapped(self) -> Go1Env:
        return self

    # ---- reset ----------------------------------------------------------------------------------
    def reset(self, key: jax.Array) -> EnvState:
        """A fresh robot: random tile (level <= max_init_level), pose, velocities, command and domain."""
        k_level, k_col, k_spawn = jax.random.split(key, 3)
        terrain_cfg = self.config.terrain
        if terrain_cfg.kind != "mixed":  # one tile: flat ground or the step-down
            level = col = jnp.zeros((), jnp.int32)
        else:
            level = jax.random.randint(k_level, (), 0, terrain_cfg.max_init_level + 1)
            col = jax.random.randint(k_col, (), 0, terrain_cfg.num_cols)
        vx_range = jnp.asarray(self.config.commands.vx_range, jnp.float32)
        k_spawn, k_group = jax.random.split(k_spawn)
        high_vel = jax.random.bernoulli(k_group, self.config.commands.high_vel_share)
        data, task = self._spawn(k_spawn, level, col, vx_range, high_vel)
        obs, task = self._observe(data, task, reset=jnp.ones((), bool))
        zero = jnp.zeros(())
        metrics = self._zero_metrics()
        info = {"truncation": zero, "first_step": jnp.ones(())}
        return EnvState(data, obs, zero, zero, task, metrics, info)

    def sample_domain(self, key: jax.Array) -> DomainParams:
        """Per-robot physical parameters; nominal ones when randomization is off."""
        r = self.config.randomization
        ks = jax.random.split(key, 7)
        n = C.NUM_JOINTS
        if not r.enabled:
            one = jnp.ones(n)
            return DomainParams(jnp.ones(()), jnp.zeros(()), jnp.zeros(3), one, one, one, jnp.zeros((), jnp.int32))
        u = lambda key, lohi, shape=(): jax.random.uniform(key, shape, minval=lohi[0], maxval=lohi[1])  # noqa: E731
        return DomainParams(
            friction=u(ks[0], r.friction),
            payload=u(ks[1], r.payload),
            com_shift=u(ks[2], r.com_shift, (3,)),
            kp_factor=u(ks[3], r.kp_factor, (n,)),
            kd_factor=u(ks[4], r.kd_factor, (n,)),
            motor_strength=u(ks[5], r.motor_strength, (n,)),
            delay=jax.random.randint(ks[6], (), 0, r.max_delay_substeps + 1),
        )

    def sample_command(
        self, key: jax.Array, vx_range: jax.Array, high_vel: jax.Array | bool = True
    ) -> tuple[jax.Array, jax.Array]:
        """(command [3], heading target []) with small xy commands zeroed. As HIMLoco's: vx comes from
        the curriculum's ``vx_range`` in the high-velocity group, from ``commands.vx_range`` otherwise,
        and the group's vy is zeroed when |vx| >= 1."""
        commands = self.config.commands
        k1, k2, k3 = jax.random.split(key, 3)
        lo = jnp.where(high_vel, vx_range[0], commands.vx_range[0])
        hi = jnp.where(high_vel, vx_range[1], commands.vx_range[1])
        vx = jax.random.uniform(k1, minval=lo, maxval=hi)
        vy = jax.random.uniform(k2, minval=commands.vy_range[0], maxval=commands.vy_range[1])
        vy = jnp.where(high_vel & (jnp.abs(vx) >= 1.0), 0.0, vy)
        if commands.heading_command:
            heading = jax.random.uniform(k3, minval=-jnp.pi, maxval=jnp.pi)
            wz = jnp.zeros(())
        else:
            heading = jnp.zeros(())
            wz = jax.random.uniform(k3, minval=commands.wz_range[0], maxval=commands.wz_range[1])
        keep = jnp.hypot(vx, vy) > commands.zero_below
        return jnp.stack([vx * keep, vy * keep, wz]), heading

    def _spawn(self, key, level, col, vx_range, high_vel) -> tuple[mjx.Data, TaskState]:
        cfg = self.config
        k_xy, k_yaw, k_q, k_v, k_cmd, k_dom, k_next = jax.random.split(key, 7)
        origin = self.terrain.origins[level, col]
        xy = origin[:2] + jax.random.uniform(k_xy, (2,), minval=-cfg.reset_xy, maxval=cfg.reset_xy)
        z = terrain_lib.height_at(self.terrain, xy) + C.START_HEIGHT
        yaw = jax.random.uniform(k_yaw, minval=-cfg.reset_yaw, maxval=cfg.reset_yaw)
        quat = jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])
        lo, hi = cfg.reset_joint_scale
        q = C.NOMINAL_Q * jax.random.uniform(k_q, (C.NUM_JOINTS,), minval=lo, maxval=hi)
        q = jnp.clip(q, C.JOINT_RANGE[:, 0], C.JOINT_RANGE[:, 1])
        qpos = jnp.concatenate([xy, z[None], quat, q])
        v = cfg.reset_base_vel
        qvel = jnp.concatenate([jax.random.uniform(k_v, (6,), minval=-v, maxval=v), jnp.zeros(C.NUM_JOINTS)])
        # Only the state is set: mjx.step recomputes every derived quantity from qpos/qvel.
        data = self._data0.replace(qpos=qpos, qvel=qvel)
        command, heading = self.sample_command(k_cmd, vx_range, high_vel)
        zeros = jnp.zeros(C.NUM_JOINTS)
        task = TaskState(
            key=k_next,
            command=command,
            heading_target=heading,
            vx_range=vx_range,
            high_vel=jnp.asarray(high_vel, bool),
            last_action=zeros,
            last_last_action=zeros,
            last_qd=zeros,
            last_feet_pos=jnp.zeros((4, 3)),
            force=jnp.zeros(3),
            step=jnp.zeros((), jnp.int32),
            clock=jnp.zeros((), jnp.int32),
            level=jnp.asarray(level, jnp.int32),
            col=jnp.asarray(col, jnp.int32),
            origin=origin,
            domain=self.sample_domain(k_dom),
            history=jnp.zeros((cfg.history_len, cfg.obs_size)),
            ep_return=jnp.zeros(()),
            ep_barrier=jnp.zeros(()),
            ep_tracking=jnp.zeros(()),
            curriculum=jnp.zeros(CURRICULUM_STATS),
            tracking_score=jnp.zeros(2),
            check_sample=jnp.zeros(4),
        )
        return data, task

    # ---- step -----------------------------------------------------------------------------------
    def randomized_model(self, domain: DomainParams) -> mjx.Model:
        """The MJX model with this robot's friction, payload and CoM shift."""
        m = self.mjx_model
        friction = m.geom_friction.at[:, 0].set(domain.friction)
        mass = m.body_mass.at[self._trunk].add(domain.payload)
        ipos = m.body_ipos.at[self._trunk].add(domain.com_shift)
        return m.replace(geom_friction=friction, body_mass=mass, body_ipos=ipos)

    @jax.named_scope("physics")
    def physics(
        self, data: mjx.Data, action: jax.Array, task: TaskState, kick: jax.Array | None = None
    ) -> tuple[mjx.Data, jax.Array]:
        """Run ``substeps`` PD-controlled physics steps; returns (data, last torque [12]). ``kick`` [3]: a
        world-frame force on the trunk for the first substep only (`_perturb`'s), none if None."""
        cfg = self.config
        model = self.randomized_model(task.domain) if cfg.randomization.enabled else self.mjx_model
        target = control.joint_targets(action, cfg.action_scale)
        prev_target = control.joint_targets(task.last_action, cfg.action_scale)
        d = task.domain
        # HIMLoco's base force acts on one physics substep only (Isaac Gym's apply_rigid_body_force_tensors
        # lasts one simulate()): a kick, not a held force.
        kick = jnp.zeros(3) if kick is None else kick

        def substep(data, i):
            tgt = jnp.where(i < task.domain.delay, prev_target, target)
            tau = control.pd_torque(
                tgt, data.qpos[7:], data.qvel[6:], cfg.kp, cfg.kd, d.kp_factor, d.kd_factor, d.motor_strength
            )
            xfrc = data.xfrc_applied.at[self._trunk, :3].set(jnp.where(i == 0, kick, 0.0))
            with small_linalg.patched(small_linalg.kernel_form(cfg.cholesky)):
                data = mjx.step(model, data.replace(ctrl=tau, xfrc_applied=xfrc))
            return data, tau

        data, taus = jax.lax.scan(substep, data, jnp.arange(cfg.substeps))
        return data, taus[-1]

    @jax.named_scope("perturb")
    def _perturb(self, data: mjx.Data, task: TaskState, key: jax.Array) -> tuple[mjx.Data, TaskState, jax.Array]:
        """Before this step's physics: a random base force every ``force_interval`` steps, velocity pushes
        every ``push_interval_s`` and this step's action delay (HIMLoco draws it in 0..decimation-1
        substeps at every step). Returns (data, task, the world-frame kick for this step's first substep).

        'himloco' (``randomization.perturbation``), as HIMLoco's ``_post_physics_step_callback``: with
        ``clock`` the policy steps done so far, the force drawn when the clock reaches a multiple of
        ``force_interval`` (on this step, ``clock + 1``) is stored in the trunk's frame for this step's
        observation and acts on the next step's first substep, rotated by the trunk's orientation then;
        pushes come when the clock is a multiple of the push interval. 'episode': both by the robot's
        episode steps; the force drawn on the step that kicks, in the world frame, and held for the
        observation until the next."""
        r = self.config.randomization
        if not r.enabled:
            return data, task, jnp.zeros(3)
        k_force, k_push, k_delay = jax.random.split(key, 3)
        delay = jax.random.randint(k_delay, (), 0, r.max_delay_substeps + 1)
        new_force = jax.random.uniform(k_force, (3,), minval=-r.base_force, maxval=r.base_force)
        push_every = max(int(round(r.push_interval_s / self.dt)), 1)
        if r.perturbation == "himloco":
            rot = trunk_rotation(data.qpos)
            kick = rot @ task.force  # drawn on the last step, in the trunk's frame (LOCAL_SPACE)
            force = jnp.where((task.clock + 1) % r.force_interval == 0, new_force, 0.0)
            push = (task.clock > 0) & (task.clock % push_every == 0)
        else:
            kick_step = task.step % r.force_interval == 0
            force = jnp.where(kick_step, new_force, task.force)
            kick = jnp.where(kick_step, force, 0.0)
            push = (task.step > 0) & (task.step % push_every == 0)
        if r.push_vel > 0:  # 0: no pushes (HIMLoco's push_robots off), not a stop
            push_v = jax.random.uniform(k_push, (2,), minval=-r.push_vel, maxval=r.push_vel)
            data = data.replace(qvel=data.qvel.at[:2].set(jnp.where(push, push_v, data.qvel[:2])))
        return data, task.replace(force=force, domain=task.domain.replace(delay=delay)), kick

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        cfg = self.config
        task = state.task
        key, k_perturb, k_cmd, k_reset = jax.random.split(task.key, 4)
        action = jnp.clip(action, -cfg.clip_actions, cfg.clip_actions)
        data, task, kick = self._perturb(state.pipeline_state, task, k_perturb)
        data, tau = self.physics(data, action, task, kick)

        bad = ~(jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel)))
        # Work on a finite state so that nothing below sees NaN; the robot is reset anyway.
        safe_qpos = jnp.where(bad, self._data0.qpos.at[3].set(1.0), data.qpos)
        safe_qvel = jnp.where(bad, 0.0, data.qvel)
        data = data.replace(qpos=safe_qpos, qvel=safe_qvel)

        kin = self._kinematics(data, task)
        first = task.step == 0
        feet_vel_w = jnp.where(first, 0.0, (kin["feet_pos"] - task.last_feet_pos) / self.dt)
        rot = kin["rot"]
        height = lambda xy: terrain_lib.height_at(self.terrain, xy)  # noqa: E731
        fallen = control.ended(cfg, kin["base_pos"], rot, kin["base_height"], height)
        if cfg.termination == "height_tilt":
            fallen = fallen | (self._count_contacts(data, self._fatal_geoms) > 0)
        quantities = StepQuantities(
            command=task.command,
            lin_vel=kin["lin_vel"],
            ang_vel=kin["ang_vel"],
            gravity=kin["gravity"],
            q=kin["q"],
            qd=kin["qd"],
            last_qd=jnp.where(first, kin["qd"], task.last_qd),
            tau=tau,
            action=action,
            last_action=task.last_action,
            last_last_action=task.last_last_action,
            base_height=kin["base_height"],
            feet_pos_b=(kin["feet_pos"] - data.qpos[:3]) @ rot,
            feet_vel_b=jnp.where(first, 0.0, feet_vel_w - data.qvel[:3]) @ rot,  # relative to the base (HIMLoco)
            collisions=self._count_contacts(data, self._penalty_geoms),
            fell=(fallen & ~bad).astype(jnp.float32),
            dt=self.dt,
            barrier_bounds=cfg.barrier_bounds,
            barrier_relax=cfg.barrier_relax,
        )
        reward, terms = compute_rewards(quantities, cfg.rewards)
        if cfg.only_positive_rewards:
            reward = jnp.maximum(reward, 0.0)
        reward = jnp.where(bad, 0.0, reward)

        timeout = task.step + 1 >= cfg.episode_steps
        terminated = fallen | bad
        done = terminated | timeout

        # Commands: resample on schedule, then track the heading.
        resample = (task.step + 1) % max(int(round(cfg.commands.resample_time / self.dt)), 1) == 0
        new_cmd, new_heading = self.sample_command(k_cmd, task.vx_range, task.high_vel)
        command = jnp.where(resample, new_cmd, task.command)
        heading = jnp.where(resample, new_heading, task.heading_target)
        if cfg.commands.heading_command:
            command = command.at[2].set(control.heading_yaw_rate(heading, yaw_of(rot)))

        ep_return = task.ep_return + reward
        ep_barrier = task.ep_barrier + jnp.where(bad, 0.0, terms.get("barrier", 0.0))
        ep_tracking = task.ep_tracking + terms.get("tracking_lin_vel", 0.0)
        score = ep_tracking / (cfg.episode_steps * max(cfg.rewards.tracking_lin_vel * self.dt, 1e-12))
        # A check is due every episode length of policy steps; HIMLoco scores the episodes ending on its step.
        since_check = task.curriculum[2] + 1.0
        on_check = done & (jnp.mod(since_check, cfg.episode_steps) == 0)
        ended = jnp.stack([score * done, done, jnp.ones_like(score), score * on_check, on_check])
        curriculum = task.curriculum + ended.astype(jnp.float32)
        task = task.replace(
            key=key,
            command=command,
            heading_target=heading,
            last_action=action,
            last_last_action=task.last_action,
            last_qd=kin["qd"],
            last_feet_pos=kin["feet_pos"],
            step=task.step + 1,
            clock=task.clock + 1,
            ep_return=ep_return,
            ep_barrier=ep_barrier,
            ep_tracking=ep_tracking,
            curriculum=curriculum,
        )
        metrics = {f"reward/{n}": v for n, v in terms.items()}
        metrics.update(
            {
                "episode/return": ep_return * done,
                # The return without the barrier term: the barrier paper's code logs this one.
                "episode/task_return": (ep_return - ep_barrier) * done,
                "episode/length": (task.step * done).astype(jnp.float32),
                "episode/done": done.astype(jnp.float32),
                "episode/fall": (terminated & ~bad).astype(jnp.float32),
                "nan_resets": bad.astype(jnp.float32),
                # Robots with a joint 0.45 rad past a barrier bound (B d > 5, where the exponential's
                # e^5 = 148 grows fast and env.barrier_relax = 5 would relax it) this step.
                "barrier_far": (barrier_exponent(kin["q"], cfg.barrier_bounds) > BARRIER_FAR).astype(jnp.float32),
                # Each robot's largest |action| after the clip: 2.3 for the bundled policy's sampled actions,
                # 43 for a paper run that diverged (its actor's means ran to tens; docs/env.md, "Barrier").
                "action_abs_max": jnp.max(jnp.abs(action), axis=-1),
                "terrain_level": task.level.astype(jnp.float32),
                "command_vx_max": task.vx_range[1],
                "command_score_low": task.tracking_score[0],
                "command_score_high": task.tracking_score[1],
                # What the check decides on (curriculum_sample 'check_step'): a few robots' mean and count.
                "command_check_score_low": task.check_sample[0],
                "command_check_score_high": task.check_sample[1],
                "command_check_episodes_low": task.check_sample[2],
                "command_check_episodes_high": task.check_sample[3],
            }
        )
        if cfg.auto_reset:
            data, task = self._auto_reset(data, task, done, kin["base_pos"], k_reset)
            reset_flag = done
        else:
            reset_flag = jnp.zeros((), bool)
        obs, task = self._observe(data, task, reset=reset_flag, kin=None if cfg.auto_reset else kin)
        info = dict(state.info)
        info["truncation"] = (timeout & ~terminated).astype(jnp.float32)
        info["first_step"] = reset_flag.astype(jnp.float32)
        return state.replace(
            pipeline_state=data,
            obs=obs,
            reward=reward,
            done=done.astype(jnp.float32),
            task=task,
            metrics=metrics,
            info=info,
        )

    def with_episode_step(self, state: EnvState, step: jax.Array) -> EnvState:
        """A freshly reset robot's ``state`` as if its episode had run ``step`` policy steps already (it times
        out ``episode_steps - step`` steps from now; HIMLoco's ``init_at_random_ep_len``). The next step's
        finite differences (foot velocities, joint acceleration) are taken from the reset state (a step-0
        robot has them zeroed instead)."""
        data = state.pipeline_state
        feet = mjx.kinematics(self.mjx_model, data).geom_xpos[self._feet]  # the reset sets qpos only
        task = state.task.replace(step=jnp.asarray(step, jnp.int32), last_feet_pos=feet, last_qd=data.qvel[6:])
        return state.replace(task=task)

    def update_curriculum(self, state: EnvState, rollout_metrics: dict) -> EnvState:
        """The trainer's hook between PPO iterations (batched ``state``): HIMLoco's command curriculum
        (`command_curriculum`); the rollout's metrics are not needed, the tasks carry its statistics."""
        return state.replace(task=command_curriculum(state.task, self.config))

    @jax.named_scope("auto_reset")
    def _auto_reset(self, data, task, done, base_pos, key) -> tuple[mjx.Data, TaskState]:
        """Replace finished robots with freshly drawn ones, moving them on the terrain curriculum."""
        terrain_cfg = self.config.terrain
        level = task.level
        if terrain_cfg.kind == "mixed" and terrain_cfg.curriculum:
            dist = jnp.linalg.norm(base_pos[:2] - task.origin[:2])
            promote = dist > terrain_cfg.tile_size / 2
            demote = (dist < jnp.linalg.norm(task.command[:2]) * self.config.episode_length_s * 0.5) & ~promote
            level = level + promote.astype(jnp.int32) - demote.astype(jnp.int32)
            k_lvl, key = jax.random.split(key)
            level = jnp.where(
                level >= terrain_cfg.num_rows, jax.random.randint(k_lvl, (), 0, terrain_cfg.num_rows), level
            )
            level = jnp.maximum(level, 0)
        new_data, new_task = self._spawn(key, level, task.col, task.vx_range, task.high_vel)
        new_task = self.carry_over(task, new_task)
        pick = lambda a, b: jnp.where(done, a, b)  # noqa: E731
        return jax.tree.map(pick, new_data, data), jax.tree.map(pick, new_task, task)

    def carry_over(self, task: TaskState, fresh: TaskState) -> TaskState:
        """``fresh``, a new episode's task, with what outlives an episode taken from ``task``, the one that
        just ended: the key stream, the curriculum's statistics and the one clock; under 'himloco'
        perturbations also the kick just drawn (HIMLoco's reset keeps its force tensor). The one list of
        it, for `_auto_reset` and for brax's reset (`piploco.wrappers.KeepFirstTask`)."""
        keep_force = self.config.randomization.perturbation == "himloco"
        return fresh.replace(
            key=task.key,
            curriculum=task.curriculum,
            tracking_score=task.tracking_score,
            check_sample=task.check_sample,
            clock=task.clock,
            force=task.force if keep_force else fresh.force,
        )

    # ---- measurements ---------------------------------------------------------------------------
    @jax.named_scope("kinematics")
    def _kinematics(self, data: mjx.Data, task: TaskState) -> dict[str, jax.Array]:
        rot = trunk_rotation(data.qpos)
        base_pos = data.qpos[:3]
        yaw = yaw_of(rot)
        sampling = self.config.terrain.height_sampling
        scan = terrain_lib.height_scan(self.terrain, base_pos, yaw, sampling=sampling)
        return {
            "rot": rot,
            "base_pos": base_pos,
            "lin_vel": rot.T @ data.qvel[:3],
            "ang_vel": data.qvel[3:6],  # free-joint angular velocity is in the body frame
            "gravity": rot.T @ jnp.array([0.0, 0.0, -1.0]),
            "q": data.qpos[7:],
            "qd": data.qvel[6:],
            "feet_pos": data.geom_xpos[self._feet],
            "scan": scan,
            "base_height": self.base_height(base_pos, yaw),
        }

    def base_height(self, base_pos: jax.Array, yaw: jax.Array) -> jax.Array:
        """The trunk's height over the terrain, as HIMLoco's ``_get_base_heights``: over the mean of its 7 x 9
        region under the trunk, read as the scan (``terrain.height_sampling``)."""
        region = terrain_lib.height_scan(
            self.terrain, base_pos, yaw, terrain_lib.BASE_HEIGHT_POINTS, self.config.terrain.height_sampling
        )
        return base_pos[2] - jnp.mean(region)

    def fallen(self, qpos: jax.Array) -> jax.Array:
        """``env.termination``'s test of a robot at ``qpos`` on this terrain, from its pose alone (what the
        step tests but its contacts: for a C model's robot, `piploco.evaluate.Sim2Sim`)."""
        rot = trunk_rotation(qpos)
        height = lambda xy: terrain_lib.height_at(self.terrain, xy)  # noqa: E731
        return control.ended(self.config, qpos[:3], rot, self.base_height(qpos[:3], yaw_of(rot)), height)

    def _count_contacts(self, data: mjx.Data, geoms: np.ndarray) -> jax.Array:
        if geoms.size == 0:
            return jnp.zeros(())
        con = data._impl.contact  # mjx.Data has no public contact field (mujoco-mjx 3.17)
        hit = jnp.isin(con.geom1, geoms) | jnp.isin(con.geom2, geoms)
        return jnp.sum(hit & (con.dist < 0)).astype(jnp.float32)

    @jax.named_scope("observe")
    def _observe(self, data, task: TaskState, reset, kin=None) -> tuple[dict, TaskState]:
        """(obs dict, task with updated history) for the current state."""
        kin = kin if kin is not None else self._kinematics(data, task)
        himloco = self.config.critic_obs == "himloco"
        if himloco:
            key, k_noise, k_heights = jax.random.split(task.key, 3)
        else:  # the keys of runs before critic_obs existed
            key, k_noise = jax.random.split(task.key)
        clean = self.layout.build(task.command, kin["ang_vel"], kin["gravity"], kin["q"], kin["qd"], task.last_action)
        scale = jnp.asarray(self.layout.noise()) * self._noise_scale
        noisy = jnp.clip(
            clean + scale * jax.random.uniform(k_noise, clean.shape, minval=-1.0, maxval=1.0),
            -obs_lib.CLIP,
            obs_lib.CLIP,
        )

        feet_h = kin["feet_pos"][:, 2] - terrain_lib.height_at(self.terrain, kin["feet_pos"][:, :2]) - C.FOOT_RADIUS
        contacts = jnp.where(reset, 0.0, (feet_h < 0.01).astype(jnp.float32))
        heights = jnp.clip(kin["base_pos"][2] - 0.5 - kin["scan"], -1.0, 1.0) * HEIGHT_SCALE
        if himloco:  # HIMLoco's noise_scales.height_measurements (0.1 m) x noise level x the heights' scale
            h_scale = HEIGHT_NOISE_M * self._noise_scale * HEIGHT_SCALE
            heights = heights + h_scale * jax.random.uniform(k_heights, heights.shape, minval=-1.0, maxval=1.0)
        d = task.domain
        privileged = jnp.concatenate(
            [
                noisy if himloco else clean,
                kin["lin_vel"] * obs_lib.LIN_VEL_SCALE,
                task.force if himloco else task.force * 0.1,
                heights,
                d.friction[None],
                d.payload[None],
                d.com_shift,
                contacts,
            ]
        )
        history = control.push_history(task.history, noisy, reset)
        obs = {"state": noisy, "history": history, "privileged_state": privileged, "velocity": kin["lin_vel"]}
        return obs, task.replace(key=key, history=history)

    def clean_observation(self, state: EnvState) -> jax.Array:
        """The noise-free o_t of ``state`` (one robot; ``obs["state"]`` without its noise): what deployment
        judges its constraints on, whatever ``critic_obs`` puts in the critic's input."""
        data, task = state.pipeline_state, state.task
        return self.noise_free_obs(data.qpos, data.qvel, task.command, task.last_action)[0]

    def noise_free_obs(self, qpos, qvel, command, last_action) -> tuple[jax.Array, jax.Array]:
        """(noise-free o_t, the trunk's rotation matrix) from a free-joint Go1's ``qpos`` / ``qvel``: MJX's
        or MuJoCo C's (`piploco.evaluate`'s sim-to-sim)."""
        rot = trunk_rotation(qpos)
        gravity = rot.T @ jnp.array([0.0, 0.0, -1.0])
        return self.layout.build(command, qvel[3:6], gravity, qpos[7:], qvel[6:], last_action), rot

    def _zero_metrics(self) -> dict[str, jax.Array]:
        names = [f"reward/{n}" for n in self.config.rewards.names() if getattr(self.config.rewards, n) != 0.0]
        names += [
            "episode/return",
            "episode/task_return",
            "episode/length",
            "episode/done",
            "episode/fall",
            "nan_resets",
            "barrier_far",
            "action_abs_max",
            "terrain_level",
            "command_vx_max",
            "command_score_low",
            "command_score_high",
            "command_check_score_low",
            "command_check_score_high",
            "command_check_episodes_low",
            "command_check_episodes_high",
        ]
        return {n: jnp.zeros(()) for n in names}


def command_curriculum(task: TaskState, config: EnvConfig) -> TaskState:
    """HIMLoco's command curriculum on a batched ``TaskState`` (fields [N, ...]).

    Once per episode length of policy steps, each group's score is the mean, over the scored episodes,
    of the episode's tracking_lin_vel sum over (max episode length x the term's per-step maximum). When
    both groups score above 0.8, the high-velocity group's vx range widens by 0.2 per side, up to
    ``commands.max_vx``. ``commands.curriculum_sample`` picks the scored episodes: HIMLoco's, those that
    end on the check's step ('check_step'), or all since the last check ('window'). The logged
    ``tracking_score`` is always the window's mean (the check-step sample is a few robots);
    ``check_sample`` holds the check-step sample's means and episode counts, whichever decides.
    """
    commands = config.commands
    if not commands.curriculum:
        return task
    acc = task.curriculum  # [N, CURRICULUM_STATS]
    due = jnp.max(acc[:, 2]) >= config.episode_steps

    def group_mean(total, count, group):  # (the group's mean, 0 where it has no episode; its episode count)
        n = jnp.sum(count * group)
        return jnp.where(n > 0, jnp.sum(total * group) / jnp.maximum(n, 1.0), 0.0), n

    passed, logged, sampled, counts = [], [], [], []
    for group in (~task.high_vel, task.high_vel):
        window, n_window = group_mean(acc[:, 0], acc[:, 1], group)
        on_step, n_on_step = group_mean(acc[:, 3], acc[:, 4], group)
        logged.append(window)
        sampled.append(on_step)
        counts.append(n_on_step)
        score, n = (on_step, n_on_step) if commands.curriculum_sample == "check_step" else (window, n_window)
        passed.append((n > 0) & (score > 0.8))
    grow = due & passed[0] & passed[1]
    lo = jnp.where(grow, jnp.maximum(task.vx_range[..., 0] - 0.2, -commands.max_vx), task.vx_range[..., 0])
    hi = jnp.where(grow, jnp.minimum(task.vx_range[..., 1] + 0.2, commands.max_vx), task.vx_range[..., 1])
    score = jnp.where(due, jnp.stack(logged), task.tracking_score)  # [2] broadcast to [N, 2]
    sample = jnp.where(due, jnp.stack(sampled + counts), task.check_sample)  # [4] broadcast to [N, 4]
    # The statistics start over; the step count keeps its remainder, so checks stay one episode length apart.
    fresh = jnp.zeros_like(acc).at[:, 2].set(jnp.mod(acc[:, 2], config.episode_steps))
    return task.replace(
        vx_range=jnp.stack([lo, hi], -1),
        curriculum=jnp.where(due, fresh, acc),
        tracking_score=jnp.broadcast_to(score, task.tracking_score.shape),
        check_sample=jnp.broadcast_to(sample, task.check_sample.shape),
    )
