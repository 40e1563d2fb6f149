"""Frozen configuration dataclasses. Each field's docstring is its `--help` text (tyro).

Shape-like settings (counts, horizons, history lengths) are static Python values; every config is
checked by its ``validate()`` before anything is traced, so a bad value fails in one line.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from piploco.go1.obs import ObsLayout

NOISE_LEVELS = {"none": 0.0, "low": 0.5, "medium": 1.0, "high": 2.0}
"""Observation-noise levels as multiples of HIMLoco's noise (its config's noise scales); the paper gives none."""
CHOLESKY = ("xla", "unrolled", "rows")
"""``EnvConfig.cholesky``'s values."""


class ConfigError(ValueError):
    """A config value is invalid. The message is one line naming the field."""


PRETRAINED = "pretrained"
"""The run directory name of the Go1 policy that ships with piploco (`run_path`)."""
PRETRAINED_RUN = Path(__file__).resolve().parent / "pretrained" / "go1_nlm"


def run_path(run_dir: str | Path) -> Path:
    """A run directory's path; ``"pretrained"`` names the bundled Go1 NLM policy
    (``piploco/pretrained/go1_nlm``, see its TRAINED.md)."""
    return PRETRAINED_RUN if str(run_dir) == PRETRAINED else Path(run_dir)


def require(cond: bool, msg: str) -> None:
    """The config checks' one helper: raise `ConfigError` with the one-line ``msg`` unless ``cond``."""
    if not cond:
        raise ConfigError(msg)


def host_field(default, *, resumable: bool = True):
    """A field of the host loop (run control): it does not shape a compiled program, so configs that
    differ only in such fields share their programs; ``resumable`` ones may also change on --resume."""
    return field(default=default, metadata={"host": True, "resumable": resumable})


def resumable_field(default):
    """A field that shapes the program but may change when a run resumes (e.g. the device count)."""
    return field(default=default, metadata={"resumable": True})


def host_defaults(cls) -> dict:
    """{name: default} of a config dataclass's `host_field`s."""
    return {f.name: f.default for f in dataclasses.fields(cls) if f.metadata.get("host")}


def resumable_names(cls) -> frozenset[str]:
    """Names of the fields that may differ between a run and its resumption."""
    return frozenset(f.name for f in dataclasses.fields(cls) if f.metadata.get("resumable"))


def cli(cls, *, args: Sequence[str], description: str, default=None):
    """Parse command-line ``args`` into ``cls`` with tyro (its fields' docstrings are the help text).

    tyro reads those docstrings with `ast.parse`. In CPython 3.11 the AST converter keeps its recursion
    count in state shared by every thread (python/cpython#106905): a garbage-collector finalizer running
    mid-conversion (orbax leaves unawaited coroutines behind after a failed restore) can let another
    thread's parse interleave and fail ours with "AST constructor recursion depth mismatch". With the
    collector paused no Python code runs inside a conversion, so none can interleave.
    """
    import gc

    import tyro

    enabled = gc.isenabled()
    gc.disable()
    try:
        return tyro.cli(cls, default=default, args=list(args), description=description)
    finally:
        if enabled:
            gc.enable()


def is_row_tile(rows: int) -> bool:
    """A fused kernel's row tile (``fused_mlp(rows=)``, ``planner.kernel_rows``): a power of two >= 16."""
    return rows >= 16 and rows & (rows - 1) == 0


FUSED_CHUNK = 64
"""The fused MLP kernels' unit of padded widths and smallest matmul block side (`fused_mlp.CHUNK`)."""

FUSED_FORMS = ("scratch", "resident", "split")
"""The fused MLP kernels' forms (`fused_mlp.FORMS`)."""

PLANNER_FORMS = (*FUSED_FORMS, "horizon")
"""``planner.kernel_form``'s values: a `FUSED_FORMS` form per network and dreamed step, or 'horizon'
(`fused_mlp.rollout`: a whole dreamed horizon in one kernel)."""


def is_block(block: int) -> bool:
    """A fused kernel's matmul block side (``fused_mlp(block=)``, ``planner.kernel_block``): a positive
    multiple of `FUSED_CHUNK`."""
    return block >= FUSED_CHUNK and block % FUSED_CHUNK == 0


FLEET_GPU = {
    "compute_dtype": "bfloat16",
    "kernel": "pallas",
    "kernel_form": "resident",
    "kernel_rows": 64,
    "kernel_block": 64,
}
"""`PlannerConfig.fleet`'s fields on a GPU: the fastest fleet planner measured (one H200, session 70:
the resident kernels at 64 rows and 64-wide blocks, 4 warps and 2 stages, against 128 rows, 128-wide
blocks and 8 warps; docs/benchmarks.md, "Planner")."""


def require_range(name: str, lo_hi: tuple[float, float]) -> None:
    lo, hi = lo_hi
    require(math.isfinite(lo) and math.isfinite(hi) and lo <= hi, f"{name}: need a finite range lo <= hi, got {lo_hi}")


@dataclass(frozen=True)
class RewardScales:
    """Reward scales (before multiplication by the policy dt). HIMLoco's values plus the barrier reward."""

    tracking_lin_vel: float = 1.0
    """exp(-|cmd_xy - v_xy|^2 / 0.25), base frame."""
    tracking_ang_vel: float = 0.5
    """exp(-(cmd_wz - w_z)^2 / 0.25)."""
    lin_vel_z: float = -2.0
    """v_z^2."""
    ang_vel_xy: float = -0.05
    """w_x^2 + w_y^2."""
    orientation: float = -0.2
    """g_x^2 + g_y^2 of the projected gravity."""
    dof_acc: float = -2.5e-7
    """sum((qdot_t - qdot_{t-1}) / dt)^2."""
    joint_power: float = -2e-5
    """sum |qdot| |tau|."""
    base_height: float = -1.0
    """(base height above the terrain under the trunk - 0.30)^2."""
    foot_clearance: float = -0.01
    """sum_feet (foot z in base frame + 0.20)^2 * |foot xy velocity in base frame|."""
    action_rate: float = -0.01
    """sum (a_t - a_{t-1})^2."""
    smoothness: float = -0.01
    """sum (a_t - 2 a_{t-1} + a_{t-2})^2."""
    barrier: float = 0.1
    """Joint control-barrier reward (paper; A=0.1269, B=11; bounds: `EnvConfig.barrier_bounds`). Scale is
    ours: the paper gives none; the barrier paper's code adds it undiscounted by dt, i.e. 50 here."""
    collision: float = -1.0
    """Number of thigh/calf contacts with the terrain (only with collision='full')."""
    termination: float = 0.0
    """Paid once when an episode ends by a fall, not a time-out (legged_gym's term; HIMLoco keeps 0)."""

    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(self))


@dataclass(frozen=True)
class TerrainConfig:
    """The terrain map and its curriculum."""

    kind: str = "mixed"
    """'flat' (a plane), 'mixed' (the HIMLoco heightfield curriculum) or 'step_down' (one platform
    of ``step_height`` that ends ``step_distance`` ahead (+x) of the spawn point: the paper's Fig. 5)."""
    num_rows: int = 10
    """Difficulty levels (rows)."""
    num_cols: int = 20
    """Terrain-type columns."""
    tile_size: float = 8.0
    """Tile edge length (m)."""
    horizontal_scale: float = 0.1
    """Heightfield grid spacing (m)."""
    border: float = 4.0
    """Flat border around the map (m)."""
    proportions: tuple[float, float, float, float, float] = (0.1, 0.2, 0.3, 0.3, 0.1)
    """Share of columns: smooth slope, rough slope, stairs up, stairs down, discrete obstacles."""
    max_init_level: int = 5
    """Robots start on levels 0..max_init_level."""
    curriculum: bool = True
    """Promote after walking > tile/2, demote below half the commanded distance."""
    seed: int = 0
    """Seed of the terrain generator."""
    step_height: float = 0.45
    """'step_down': height of the drop (m)."""
    step_distance: float = 1.0
    """'step_down': distance from the spawn point to the edge (m, along +x)."""
    height_sampling: str = "himloco"
    """How the 187-point scan and the base-height region read the grid. 'himloco' (HIMLoco's
    ``_get_heights``): the lowest of the sample at the point's cell corner and its +x and +y neighbours.
    'bilinear': interpolated, the surface the physics sees (piploco before session 62; a run directory
    whose config predates this field reads as 'bilinear'). Foot heights, spawn heights and the trunk
    test read bilinearly either way."""

    def validate(self) -> None:
        require(
            self.height_sampling in ("himloco", "bilinear"),
            f"terrain.height_sampling must be 'himloco' or 'bilinear', got {self.height_sampling!r}",
        )
        require(
            self.kind in ("flat", "mixed", "step_down"),
            f"terrain.kind must be 'flat', 'mixed' or 'step_down', got {self.kind!r}",
        )
        require(self.step_height > 0 and self.step_distance > 0, "terrain.step_height and step_distance must be > 0")
        require(self.num_rows >= 1 and self.num_cols >= 1, "terrain.num_rows and num_cols must be >= 1")
        require(self.tile_size > 3.5, f"terrain.tile_size must exceed the 3 m platform, got {self.tile_size}")
        require(0.02 <= self.horizontal_scale <= 0.5, "terrain.horizontal_scale must be in [0.02, 0.5] m")
        require(self.border >= 0, "terrain.border must be >= 0")
        require(
            len(self.proportions) == 5 and all(p >= 0 for p in self.proportions) and sum(self.proportions) > 0,
            f"terrain.proportions must be 5 non-negative shares with a positive sum, got {self.proportions}",
        )
        require(0 <= self.max_init_level < self.num_rows, "terrain.max_init_level must be in [0, num_rows)")


@dataclass(frozen=True)
class CommandConfig:
    """Velocity commands."""

    vx_range: tuple[float, float] = (-1.0, 1.0)
    """Forward velocity range (m/s); the curriculum widens it for the high-velocity group only."""
    vy_range: tuple[float, float] = (-1.0, 1.0)
    """Lateral velocity range (m/s)."""
    wz_range: tuple[float, float] = (-1.0, 1.0)
    """Yaw-rate range (rad/s) when heading_command is off."""
    heading_command: bool = True
    """Sample a heading and track it with wz = clip(0.5 * heading error, -2, 2)."""
    resample_time: float = 10.0
    """Seconds between command resamples."""
    zero_below: float = 0.2
    """|cmd_xy| at or below this is set to zero."""
    curriculum: bool = True
    """HIMLoco's command curriculum: once per episode length, widen the high-velocity group's vx range
    by 0.2 per side when the finished episodes' linear-tracking sum over the maximum episode length
    exceeds 80 % of its maximum in both groups."""
    curriculum_sample: str = "check_step"
    """Which finished episodes a curriculum check scores: 'check_step' (HIMLoco: only the episodes that
    end on the check's policy step, a handful of robots, so the 0.8 threshold is crossed by chance long
    before the mean reaches it, and a widening is never undone) or 'window' (every episode finished
    since the last check: the same mean with little noise, so the range widens only once the mean
    itself passes 0.8)."""
    max_vx: float = 2.0
    """Curriculum limit of |vx| (m/s) (HIMLoco's Go1 max_curriculum)."""
    high_vel_share: float = 0.2
    """Share of robots in the high-velocity group, whose vx comes from the widened range and whose vy
    is zeroed when |vx| >= 1 (HIMLoco: the first 20 % of robot indices; here each robot draws its
    membership at its first reset and keeps it)."""

    def validate(self) -> None:
        for name in ("vx_range", "vy_range", "wz_range"):
            require_range(f"commands.{name}", getattr(self, name))
        require(self.resample_time > 0, "commands.resample_time must be > 0")
        require(self.zero_below >= 0, "commands.zero_below must be >= 0")
        require(self.max_vx >= max(abs(v) for v in self.vx_range), "commands.max_vx must cover vx_range")
        require(0 <= self.high_vel_share <= 1, "commands.high_vel_share must be in [0, 1]")
        require(
            self.curriculum_sample in ("check_step", "window"),
            f"commands.curriculum_sample must be 'check_step' or 'window', got {self.curriculum_sample!r}",
        )


@dataclass(frozen=True)
class RandomizationConfig:
    """Per-robot domain randomization and perturbations (HIMLoco ranges)."""

    enabled: bool = True
    """Master switch; off gives nominal parameters and no perturbations."""
    friction: tuple[float, float] = (0.6, 1.125)
    """Contact friction coefficient (robot and ground). HIMLoco draws the robot's in 0.2..1.25 and
    PhysX averages it with the ground's 1.0, so its contacts see 0.6..1.125; MuJoCo takes the larger
    of two geoms' frictions, so piploco sets this effective value on every geom."""
    payload: tuple[float, float] = (-1.0, 2.0)
    """Mass added to the trunk (kg)."""
    com_shift: tuple[float, float] = (-0.05, 0.05)
    """Trunk centre-of-mass shift per axis (m)."""
    kp_factor: tuple[float, float] = (0.9, 1.1)
    """Multiplier of Kp, per joint."""
    kd_factor: tuple[float, float] = (0.9, 1.1)
    """Multiplier of Kd, per joint."""
    motor_strength: tuple[float, float] = (0.9, 1.1)
    """Multiplier of the PD torque, per joint (HIMLoco samples it but never applies it; we apply it)."""
    max_delay_substeps: int = 3
    """Action delay drawn from 0..max physics substeps at every policy step, as HIMLoco's (0 disables)."""
    base_force: float = 30.0
    """Random force on the trunk, U(-f, f) N per axis, drawn every ``force_interval`` policy steps and
    applied for one physics substep (a kick, as HIMLoco's one-simulate() force tensor)."""
    force_interval: int = 8
    """Policy steps between base-force kicks."""
    push_vel: float = 1.0
    """Pushes set the base xy velocity to U(-v, v) m/s; 0: no pushes."""
    push_interval_s: float = 16.0
    """Seconds between pushes."""
    perturbation: str = "himloco"
    """How kicks and pushes are timed and framed. 'himloco' (default), as HIMLoco's ``legged_robot.py``:
    one clock for every robot (its ``common_step_counter``: policy steps since the env started, kept
    across resets), so every robot is kicked when the clock reaches a multiple of ``force_interval`` and
    pushed at each multiple of the push interval, whatever its episode's age; the force is drawn in the
    trunk's frame (``LOCAL_SPACE``), acts on the next step's first physics substep, and the critic sees it
    in the observation of the step that draws it only (zero otherwise). 'episode': piploco's before
    session 61: each robot's episode steps time both (a robot is pushed only at its episode's 800th
    step), the force acts in the world frame on the step that draws it, and the critic sees the last
    kick's force for ``force_interval`` steps. A run directory whose config predates this field reads as
    'episode', which it trained with."""

    def validate(self) -> None:
        for name in ("friction", "payload", "com_shift", "kp_factor", "kd_factor", "motor_strength"):
            require_range(f"randomization.{name}", getattr(self, name))
        require(self.friction[0] > 0, "randomization.friction must be > 0")
        require(
            self.perturbation in ("himloco", "episode"),
            f"randomization.perturbation must be 'himloco' or 'episode', got {self.perturbation!r}",
        )
        require(0 <= self.max_delay_substeps <= 3, "randomization.max_delay_substeps must be in 0..3")
        require(self.base_force >= 0 and self.push_vel >= 0, "randomization forces must be >= 0")
        require(self.force_interval >= 1, "randomization.force_interval must be >= 1")
        require(self.push_interval_s > 0, "randomization.push_interval_s must be > 0")


@dataclass(frozen=True)
class EnvConfig:
    """The Go1 locomotion environment."""

    collision: str = "feet"
    """'feet' (foot spheres only, fast) or 'full' (trunk/hip/thigh/calf contacts terminate or are penalized)."""
    physics_dt: float = 0.005
    """Physics step (s): PD at 200 Hz."""
    substeps: int = 4
    """Physics steps per policy step (policy at 50 Hz)."""
    episode_length_s: float = 20.0
    """Episode length (s) before a time-out."""
    random_initial_step: bool = True
    """Training starts every robot's first episode at a random step in [0, episode steps) (HIMLoco's
    ``init_at_random_ep_len``), so that time-outs, and the episodes a command-curriculum check scores,
    spread over the steps instead of all falling on multiples of the episode length. Applied once, by
    the trainer at its first reset (``Go1Env.with_episode_step``)."""
    kp: float = 40.0
    """PD stiffness (N m / rad)."""
    kd: float = 1.0
    """PD damping (N m s / rad)."""
    action_scale: float = 0.25
    """Joint target = nominal + action_scale * action."""
    clip_actions: float = 100.0
    """Actions are clipped to +-this."""
    noise_level: str = "medium"
    """Observation noise: none, low (0.5x), medium (1x HIMLoco), high (2x)."""
    critic_obs: str = "himloco"
    """What the critic's ``privileged_state`` holds. 'himloco' (HIMLoco's ``compute_observations``):
    o_t with the actor's own noise sample, the base force unscaled (N), and the 187 heights with
    uniform noise of +-0.1 m x the noise level (+-0.5 in their scaled units at 'medium'). 'clean': o_t,
    the force x 0.1 and the heights noise-free (piploco before session 62; a run directory whose config
    predates this field reads as 'clean'). Either way ``Go1Env.clean_observation`` gives the noise-free
    o_t, which deployment judges its constraints on."""
    only_positive_rewards: bool = False
    """Clip each step's total reward at 0 (legged_gym's option against learning to fall early).
    Off by default: HIMLoco's figures allow negative totals."""
    use_ang_vel: bool = True
    """Keep base angular velocity in o_t (45 dims); off gives the paper's list (42 dims)."""
    history_len: int = 6
    """Observation history length M kept in the state (newest first)."""
    solver_iterations: int = 4
    """Newton iterations."""
    ls_iterations: int = 5
    """Line-search iterations."""
    cholesky: str = "rows"
    """Who factorizes MJX's small dense matrices on a GPU (the mass matrix and the Newton solver's
    Hessian) and solves with them: 'rows' (default) or 'unrolled', `piploco.small_linalg`'s Triton
    kernels over every robot's 18 x 18 matrix in one call, or 'xla' (jax.scipy's routines: cuSOLVER's
    batched ones). The same physics every way, up to float32 rounding. On one H200 at 8192 robots
    'rows' steps the env 42 % faster than 'xla' (flat; mixed terrain 26 %) and trains NLM 13 % faster,
    for 6-15 s more compile per program; 'unrolled' is about as fast but compiles 66-105 s longer
    (docs/benchmarks.md, "Session 66" to "Session 68"). Off a GPU every value runs jax.scipy's routines
    (LAPACK: faster there than the algorithm in XLA ops)."""
    joint_frictionloss: bool = True
    """Model the joints' dry friction (go1_facts); each joint adds a constraint row to every solve."""
    joint_limits: bool = True
    """Hard joint range limits in the physics (one constraint row per joint); the rewards and planner
    constraints use the ranges either way."""
    termination: str = "height_tilt"
    """What ends an episode before its time-out. 'height_tilt': the trunk lower than ``min_base_height``
    over the terrain or tilted past arccos(``max_tilt_cos``), or (collision='full') a trunk or hip contact.
    'trunk': HIMLoco's rule, the trunk touching the terrain, tested kinematically (any point of the trunk
    collision box's surface below the terrain under it), since with feet-only collisions the trunk passes
    through the ground. 'trunk' keeps robots in poses the tilt test ends (in a GPU run the joints then went
    far past the barrier's bounds): it needs a finite ``barrier_relax`` (unless ``rewards.barrier`` is 0); training
    (``TrainConfig.check_trainable``) refuses it under the unrelaxed barrier, with which a paper run
    diverged (session 58, docs/env.md)."""
    min_base_height: float = 0.15
    """Terminate when the trunk is lower than this above the terrain (m; termination 'height_tilt')."""
    max_tilt_cos: float = 0.5
    """Terminate when the projected gravity's z exceeds -this (tilt past 60 degrees; 'height_tilt')."""
    auto_reset: bool = True
    """Reset finished robots inside step (off for brax's own AutoResetWrapper)."""
    reset_joint_scale: tuple[float, float] = (0.5, 1.5)
    """Reset joints at q_nominal * U(lo, hi)."""
    reset_base_vel: float = 0.5
    """Reset base velocities U(-v, v)."""
    reset_xy: float = 1.0
    """Reset base xy offset U(-d, d) from the tile origin (m)."""
    reset_yaw: float = 3.141592653589793
    """Reset heading U(-y, y) (rad); 0 faces every robot along +x."""
    barrier_bounds: str = "data"
    """The barrier reward's joint bounds: 'data' (fitted from a trained policy's walking, as the barrier
    paper's code does; go1/barrier_bounds.json) or 'urdf' (the joint ranges around the nominal pose,
    piploco's bounds before session 10; a run directory whose config predates this field reads as 'urdf')."""
    barrier_relax: float = float("inf")
    """If finite, the barrier's exponentials e^{B d} (d a joint's distance past a bound) continue
    linearly past B d = this (``rewards.relaxed_exp``: C1, finite); 5 is 0.45 rad past a data bound,
    which walking (the bounds' 0.5-99.5 percentiles) does not reach and exploration only rarely. ``inf``
    (default) is the paper's pure exponential, under which a thigh 3 rad past its data bound (inside its
    URDF range) gives e^33 ~ 2e14: that wrecked a CPU run with ``solver_iterations=1`` (docs/env.md,
    "Barrier reward"); 5 is advised with cheaper solves and required with ``termination='trunk'``
    (a trunk-terminated GPU run diverged unrelaxed, session 58) and with ``solver_iterations=1`` (two
    1-iteration paper runs from scratch diverged unrelaxed, session 64); training refuses ``inf`` with either
    (``TrainConfig.check_trainable``). The metric ``barrier_far`` counts the robot-steps
    past B d = 5 either way."""
    terrain: TerrainConfig = field(default_factory=TerrainConfig)
    commands: CommandConfig = field(default_factory=CommandConfig)
    randomization: RandomizationConfig = field(default_factory=RandomizationConfig)
    rewards: RewardScales = field(default_factory=RewardScales)

    @property
    def dt(self) -> float:
        return self.physics_dt * self.substeps

    @property
    def episode_steps(self) -> int:
        return int(round(self.episode_length_s / self.dt))

    @property
    def obs_size(self) -> int:
        return ObsLayout(self.use_ang_vel).size

    def validate(self) -> None:
        require(self.collision in ("feet", "full"), f"env.collision must be 'feet' or 'full', got {self.collision!r}")
        require(
            self.cholesky in CHOLESKY,
            f"env.cholesky must be {' or '.join(map(repr, CHOLESKY))}, got {self.cholesky!r}",
        )
        require(
            self.barrier_bounds in ("urdf", "data"),
            f"env.barrier_bounds must be 'urdf' or 'data', got {self.barrier_bounds!r}",
        )
        require(
            self.noise_level in NOISE_LEVELS,
            f"env.noise_level must be one of {tuple(NOISE_LEVELS)}, got {self.noise_level!r}",
        )
        require(
            self.critic_obs in ("himloco", "clean"),
            f"env.critic_obs must be 'himloco' or 'clean', got {self.critic_obs!r}",
        )
        require(0 < self.physics_dt <= 0.02, f"env.physics_dt must be in (0, 0.02], got {self.physics_dt}")
        require(self.substeps >= 1, f"env.substeps must be >= 1, got {self.substeps}")
        require(self.episode_length_s > self.dt, "env.episode_length_s must exceed one policy step")
        require(self.kp > 0 and self.kd >= 0, "env.kp must be > 0 and env.kd >= 0")
        require(self.action_scale > 0 and self.clip_actions > 0, "env.action_scale and clip_actions must be > 0")
        require(1 <= self.history_len <= 64, f"env.history_len must be in 1..64, got {self.history_len}")
        require(self.solver_iterations >= 1 and self.ls_iterations >= 1, "env solver iterations must be >= 1")
        require(self.barrier_relax > 0, f"env.barrier_relax must be > 0 (inf: unrelaxed), got {self.barrier_relax}")
        require(0 < self.max_tilt_cos <= 1, "env.max_tilt_cos must be in (0, 1]")
        require(
            self.termination in ("height_tilt", "trunk"),
            f"env.termination must be 'height_tilt' or 'trunk', got {self.termination!r}",
        )
        require_range("env.reset_joint_scale", self.reset_joint_scale)
        require(self.reset_xy >= 0 and self.reset_yaw >= 0, "env.reset_xy and reset_yaw must be >= 0")
        self.terrain.validate()
        self.commands.validate()
        self.randomization.validate()


VARIANTS = ("none", "himloco", "nlm", "plm", "flm")
TABLE_I_HISTORY = {"none": 1, "himloco": 6, "nlm": 1, "plm": 6}
"""Observation history per variant, the paper's Table I (FLM's is its horizon H)."""


@dataclass(frozen=True)
class PPOConfig:
    """Asymmetric actor-critic PPO (HIMLoco / rsl_rl settings)."""

    num_envs: int = 4096
    """Parallel robots."""
    num_steps: int = 100
    """Policy steps per robot per iteration (HIMLoco's num_steps_per_env; legged_gym's default is 24)."""
    num_epochs: int = 5
    """Passes over each rollout."""
    num_minibatches: int = 4
    """Minibatches per epoch (split over robots, whole sequences kept)."""
    gamma: float = 0.99
    """Discount."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    clip: float = 0.2
    """Policy ratio clip."""
    value_clip: float = 0.2
    """Value clip around the rollout's values."""
    value_coef: float = 1.0
    """Value-loss weight."""
    entropy_coef: float = 0.01
    """Entropy bonus weight."""
    learning_rate: float = 1e-3
    """Initial Adam learning rate."""
    schedule: str = "adaptive"
    """'adaptive' (KL-driven) or 'fixed' learning rate."""
    desired_kl: float = 0.01
    """KL target of the adaptive schedule (> 2x: lr / 1.5, < x/2: lr * 1.5)."""
    min_lr: float = 1e-5
    """Lower bound of the adaptive learning rate."""
    max_lr: float = 1e-2
    """Upper bound of the adaptive learning rate."""
    max_kl: float = float("inf")
    """KL limit per iteration: once a minibatch's KL from the rollout policy exceeds it, the actor-critic
    is not stepped again until the next rollout (the internal model still is). ``inf``: off, as in HIMLoco."""
    max_grad_norm: float = 1.0
    """Global-norm gradient clip."""
    init_std: float = 1.0
    """Initial action std."""
    actor_hidden: tuple[int, ...] = (512, 256, 128)
    """Actor MLP widths."""
    critic_hidden: tuple[int, ...] = (512, 256, 128)
    """Critic MLP widths."""
    normalize_obs: bool = True
    """Running mean/std normalization of actor and critic observations (saved with the policy)."""
    normalize_dreams: bool = False
    """With ``normalize_obs``, also normalize the dreamed observations the NLM / PLM actor sees by the same
    running statistics (clipped at 5 std), so every observation-space input reaches it on one scale; off:
    raw, as every policy before session 60 trained (no effect for the other variants)."""

    def validate(self) -> None:
        require(self.num_envs >= 1 and self.num_steps >= 1, "ppo.num_envs and ppo.num_steps must be >= 1")
        require(self.num_epochs >= 1 and self.num_minibatches >= 1, "ppo.num_epochs and num_minibatches must be >= 1")
        require(
            self.num_envs % self.num_minibatches == 0,
            f"ppo.num_envs ({self.num_envs}) must be divisible by ppo.num_minibatches ({self.num_minibatches})",
        )
        require(0 < self.gamma <= 1 and 0 <= self.gae_lambda <= 1, "ppo.gamma must be in (0, 1], gae_lambda in [0, 1]")
        require(self.clip > 0 and self.value_clip > 0, "ppo.clip and ppo.value_clip must be > 0")
        require(self.learning_rate > 0, f"ppo.learning_rate must be > 0, got {self.learning_rate}")
        require(
            self.schedule in ("adaptive", "fixed"), f"ppo.schedule must be 'adaptive' or 'fixed', got {self.schedule!r}"
        )
        require(0 < self.min_lr <= self.max_lr, "ppo.min_lr must be in (0, max_lr]")
        require(self.max_kl > 0, f"ppo.max_kl must be > 0 (inf: off), got {self.max_kl}")
        require(
            self.normalize_obs or not self.normalize_dreams,
            "ppo.normalize_dreams needs ppo.normalize_obs (the dreams take the observations' running statistics)",
        )
        require(
            self.desired_kl > 0 and self.max_grad_norm > 0 and self.init_std > 0, "ppo kl/grad-norm/std must be > 0"
        )
        require(all(h >= 1 for h in self.actor_hidden + self.critic_hidden), "ppo hidden widths must be >= 1")


@dataclass(frozen=True)
class ModelConfig:
    """The internal model: velocity estimator and Dreamer (or HIMLoco's estimator)."""

    variant: str = "nlm"
    """'none' (plain asymmetric PPO), 'himloco', 'nlm', 'plm' or 'flm'."""
    horizon: int = 5
    """Dream horizon H."""
    history: int = 0
    """Observation history M of the velocity estimator and the encoders (FLM uses M = H); 0 takes
    the paper's Table I for the variant: NLM 1 (the current observation only), HIMLoco and PLM 6."""
    latent_dim: int = 16
    """Encoder latent size."""
    num_prototypes: int = 32
    """SwAV prototypes."""
    hidden: tuple[int, ...] = (512, 256, 128)
    """Dreamer MLP widths (dynamics, cloned policy, reward, value)."""
    estimator_hidden: tuple[int, ...] = (128, 64)
    """Velocity-estimator and encoder MLP widths (HIMLoco)."""
    max_grad_norm: float = 10.0
    """Global-norm clip of the internal model's Adam."""
    sinkhorn_eps: float = 0.05
    """Sinkhorn entropy."""
    sinkhorn_iters: int = 3
    """Sinkhorn iterations."""
    swav_temperature: float = 3.0
    """Temperature of the swapped prediction's softmax (HIMLoco's estimator)."""
    dynamics_stride: int = 1
    """The multi-step dynamics and reward losses dream H steps from every ``dynamics_stride``-th step of
    the rollout (1: from every step with a full horizon, T - H + 1 starts). The dreams from neighbouring
    starts overlap in all but one step; a stride of H still uses each transition about once, at one
    depth, for about 1/H of the cost (the TD-MPC family cited by the paper samples subsequences, not every start)."""
    compute_dtype: str = "float32"
    """The internal model's networks in its training loss: 'float32' or 'bfloat16' (mixed precision:
    the weights cast down once per minibatch, each network's input cast down and its output back to
    float32, so the dreamed states, residual updates, losses, gradients, Adam and the weights stay
    float32). The rollout's dreams (what the actor sees) and the planner are unaffected."""

    @property
    def history_len(self) -> int:
        """The observations the model reads: H for FLM, else ``history`` or Table I's."""
        if self.variant == "flm":
            return self.horizon
        return self.history or TABLE_I_HISTORY[self.variant]

    def validate(self) -> None:
        require(self.variant in VARIANTS, f"model.variant must be one of {VARIANTS}, got {self.variant!r}")
        require(1 <= self.horizon <= 32, f"model.horizon must be in 1..32, got {self.horizon}")
        require(0 <= self.history <= 64, f"model.history must be in 0..64 (0: Table I's), got {self.history}")
        require(self.latent_dim >= 1 and self.num_prototypes >= 2, "model.latent_dim >= 1 and num_prototypes >= 2")
        require(self.sinkhorn_eps > 0 and self.sinkhorn_iters >= 1, "model sinkhorn eps > 0 and iters >= 1")
        require(self.max_grad_norm > 0 and self.swav_temperature > 0, "model grad norm and temperature must be > 0")
        require(self.dynamics_stride >= 1, f"model.dynamics_stride must be >= 1, got {self.dynamics_stride}")
        require(
            self.compute_dtype in ("float32", "bfloat16"),
            f"model.compute_dtype: 'float32' or 'bfloat16', not {self.compute_dtype!r}",
        )


@dataclass(frozen=True)
class TrainConfig:
    """A training run. Fields made with `host_field` steer the host loop only (they never shape a
    compiled program, so runs that differ only in them share programs); those and the
    `resumable_field`s may change when a run resumes."""

    env: EnvConfig = field(default_factory=EnvConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    num_iterations: int = host_field(2000)
    """PPO iterations (each num_envs x num_steps policy steps)."""
    seed: int = host_field(0, resumable=False)
    """Random seed (training and initialization; the terrain has its own)."""
    num_seeds: int = 1
    """Seeds trained side by side in one vmapped program (seed, seed+1, ...)."""
    log_every: int = 10
    """Iterations per jitted chunk: progress and TensorBoard are updated between chunks."""
    checkpoint_every: int = host_field(100)
    """Iterations between checkpoints (rounded up to whole chunks); 0 keeps only the final one."""
    run_dir: str = host_field("runs/piploco")
    """Where checkpoints, TensorBoard events and the summary go."""
    resume: bool = host_field(False)
    """Continue from the latest checkpoint in run_dir."""
    init_from: str = host_field("")
    """Start a new run from another run's latest weights (its checkpoint's ``policy`` item: actor-critic and
    internal-model parameters, observation normalizers; ``pretrained`` names the bundled policy). The
    optimizers, learning rate, robots and curricula start afresh at iteration 0. The networks must have
    this run's shapes; ignored on --resume, which continues the run's own checkpoint."""
    tensorboard: bool = host_field(True)
    """Write TensorBoard event files."""
    progress: bool = host_field(True)
    """Show a progress bar."""
    time_limit_s: float = host_field(0.0)
    """Stop (checkpointing first) before a chunk of ``log_every`` iterations that would end past this many
    seconds of training, judged by the fastest chunk so far; 0 means no limit."""
    max_reward_per_step: float = host_field(1e3)
    """Stop, keeping the last checkpoint, after a chunk whose mean reward per step (``reward/total``, over
    robots, steps and seeds) exceeds this in magnitude: the run has blown up. Every healthy run on
    record stayed within 0.05 (1.4 with ``--env.rewards.barrier 50``) and session 60's relaxed diverged
    runs within 4; the unrelaxed blow-ups (sessions 54, 58, 64) reached -7.6e11 to -1.7e14, and session
    64's trained on 290 iterations past it. 0 turns the check off."""
    num_devices: int = resumable_field(1)
    """Devices to shard the robots over (data parallel on a jax.sharding mesh); 0 uses all of them."""
    distributed: bool = resumable_field(False)
    """Call jax.distributed.initialize() first (several hosts; set its coordinator through the env)."""

    def check_trainable(self) -> None:
        """What only training refuses (a run directory trained so still loads and evaluates)."""
        env = self.env
        bounded = env.barrier_relax < float("inf") or env.rewards.barrier == 0  # the barrier relaxed, or off
        require(
            env.termination != "trunk" or bounded,
            "env.termination='trunk' needs a finite env.barrier_relax (e.g. --env.barrier-relax 5): with the "
            "unrelaxed barrier a trunk-terminated paper run reached -2.7e12 reward per step; relaxed, one still "
            "diverged (docs/env.md, 'Termination')",
        )
        require(
            env.solver_iterations > 1 or bounded,
            "env.solver_iterations=1 needs a finite env.barrier_relax (e.g. --env.barrier-relax 5): with the "
            "unrelaxed barrier both 1-iteration paper runs from scratch diverged, the barrier term below -1e11 per "
            "step by iteration 60 (docs/env.md, 'Barrier reward')",
        )

    def validate(self) -> None:
        self.env.validate()
        self.ppo.validate()
        self.model.validate()
        window = self.model.history_len
        require(
            self.env.history_len >= window,
            f"env.history_len ({self.env.history_len}) must cover the model's window of {window} observations "
            f"(model.{'horizon' if self.model.variant == 'flm' else 'history'}): pass --env.history-len {window}",
        )
        require(self.num_iterations >= 1, f"num_iterations must be >= 1, got {self.num_iterations}")
        require(
            self.max_reward_per_step >= 0,
            f"max_reward_per_step must be >= 0 (0: no check), got {self.max_reward_per_step}",
        )
        require(self.num_seeds >= 1, f"num_seeds must be >= 1, got {self.num_seeds}")
        require(self.log_every >= 1, f"log_every must be >= 1, got {self.log_every}")
        require(self.checkpoint_every >= 0, f"checkpoint_every must be >= 0, got {self.checkpoint_every}")
        require(bool(self.run_dir), "run_dir must be a path")
        require(
            self.run_dir != PRETRAINED and run_path(self.run_dir).resolve() != PRETRAINED_RUN,
            "run_dir names the bundled pretrained policy: train into another directory",
        )
        require(self.num_devices >= 0, f"num_devices must be >= 0, got {self.num_devices}")
        if self.num_devices > 1:
            per_mb = self.ppo.num_envs // self.ppo.num_minibatches
            require(
                self.ppo.num_envs % self.num_devices == 0 and per_mb % self.num_devices == 0,
                f"ppo.num_envs ({self.ppo.num_envs}) and its minibatches ({per_mb}) must divide over "
                f"num_devices ({self.num_devices})",
            )


@dataclass(frozen=True)
class PlannerConfig:
    """Algorithm 1's settings. The sizes, discount, lambda and beta are the paper's Table I; the
    fields after ``constraint_budget`` make it work in closed loop (docs/planner.md, deviations)."""

    horizon: int = 10
    """Planning horizon H."""
    iterations: int = 6
    """MPPI iterations N."""
    num_samples: int = 500
    """Gaussian samples M."""
    num_policy_samples: int = 30
    """Cloned-policy samples M_pi."""
    num_elites: int = 60
    """Elite set size."""
    gamma: float = 0.99
    """Discount."""
    constraint_weight: float = 1.0
    """lambda."""
    momentum: float = 0.95
    """beta: weight of the new elite fit."""
    temperature: float = 0.5
    """T: elite weights softmax((R - R_max) / (T * std of the elite returns)), so the weighting does
    not depend on the scale of the returns (the paper's softmax(T (R - R_max)) on dt-scaled
    returns weights the elites uniformly)."""
    constraint_budget: float = 0.0
    """b: samples with C <= b are feasible."""
    init_std: float = 0.3
    """Action std of the Gaussian at the start of each call (policy warm start) or at t = 0."""
    min_std: float = 0.05
    """Lower clip of the action and command std."""
    max_std: float = 2.0
    """Upper clip of the action and command std."""
    command_std: float = 0.3
    """Std of the command samples around the target command at the start of each call."""
    policy_noise: float = 0.1
    """Gaussian noise on the cloned policy's samples (the first stays noise-free)."""
    warm_start: str = "policy"
    """'policy': every call centres the Gaussian on the noise-free cloned-policy dream under the
    target command and the command samples on the target; 'shift': the paper's previous mean
    shifted by one step and the previous command distribution (the policy dream only at t = 0)."""
    command_weight: float = 1.0
    """Reference governor: weight of sum_k gamma^k r_track(nu, nu_tgt) over the infinite horizon,
    r_track being the env's tracking rewards (scales from the run) of nu as if tracked exactly. It
    anchors nu at the target, which the model's own reward (tracking of nu) does not."""
    action_prior: float = 0.05
    """Weight of the penalty sum_k gamma^k ||a_k - a_pi_k||^2 on each candidate's distance from the
    noise-free cloned-policy plan a_pi (a trust region around the policy the model was trained on,
    against plans that exploit model error); 0 turns it off."""
    trust_region: float = 0.0
    """If > 0: a constraint |nu - nu_tgt| <= trust_region per axis; 0 turns it off."""
    command_low: tuple[float, float, float] = (-2.5, -2.5, -1.5)
    """Lower bounds of the command samples (vx, vy, wz); the target must lie strictly inside."""
    command_high: tuple[float, float, float] = (2.5, 2.5, 1.5)
    """Upper bounds of the command samples."""
    fallback_margin: float = 0.0
    """Apply the plan only if its objective R - lambda C beats the noise-free cloned-policy plan's
    (under the target) by more than this and it violates the constraints no more than that plan
    (or the budget); otherwise apply the policy's action and the target. Negative turns it off."""
    feasible_only: bool = False
    """Apply the plan only if its predicted violation is within the budget (C <= b); otherwise apply
    the policy's action and the target (the fallback): where the model sees no safe plan, the
    least-violating one is the model's most exploited, so the policy acts."""
    model_error_gate: float = 0.0
    """If > 0: apply the policy's action and the target (the fallback) whenever the model's last
    one-step prediction missed the observed o_t by more than this (mean squared error over o_t, the
    command slots aside): plan only where the model has just been right. 0 turns it off; the error
    is reported (``model_error``) either way."""
    constraint_offset: float = 0.0
    """Offset-free constraints: if > 0, every constraint is evaluated on the dreamed o_{t+k} plus this
    times the last call's one-step prediction error d = o_t - o^_t (command slots aside), the
    standard disturbance estimate of offset-free MPC: where the model has just under-predicted a
    roll or a joint angle, the bounds bind that much earlier. The dynamics, reward and value still
    see the plain dream. 0 turns it off; it needs the Planner's ``obs_size``."""
    tilt_guard: float | None = None
    """If set: apply the plan only if the peak of each guarded quantity over its dream (the
    Planner's ``guard``; `deploy.make_planner` guards abs(roll) and abs(pitch)) exceeds the
    noise-free policy plan's peak by at most this; otherwise the policy acts (the fallback). A
    relative test between two dreams of one model, so a bias the model has in both cancels: the
    planner may trade tracking and joint margins for nothing the model sees as a worse tilt than
    the policy's. A negative margin asks for a dreamed peak that much *below* the policy plan's
    (with ``guard_samples``: the search looks for plans that tilt less than the policy). None
    (default) turns it off."""
    tilt_gate: float | None = None
    """If set (rad): the policy's action and the target act (the fallback) wherever the *observed* o_t
    is tilted beyond this, a guarded quantity (the Planner's ``guard``: abs roll and pitch) above it.
    There the robot is outside the roll / pitch bound the plans are held to, where the blind model
    has least data (a fall, a drop off a step): the policy the model was distilled from acts, and the
    planner resumes once the robot is back inside. A test on the real state, unlike ``tilt_guard``'s
    on two dreams. None (default) turns it off."""
    guard_samples: bool = False
    """With ``tilt_guard`` set: the guard also ranks every candidate in the search. A candidate whose
    dreamed peak of a guarded quantity exceeds the noise-free policy plan's by more than
    ``tilt_guard`` counts the excess as a constraint violation (and pays lambda times it), so the
    elites, and the plan, are drawn from candidates the final guard accepts rather than rejected
    after the search. False (default): the guard only gates the final plan."""
    searched_actions: tuple[int, ...] | None = None
    """If set: the indices of the action dimensions the search varies; every other dimension of every
    candidate, of the elites' mean and of the applied plan is the noise-free cloned-policy plan's
    (the search's subspace; e.g. the Go1's calves only, 2, 5, 8, 11). None (default): all."""
    search_near_limit: float | None = None
    """If set (rad): the search's subspace is chosen per call, as the action dimensions whose joint the
    noise-free policy plan's dream brings within this distance of a limit at some step of the
    horizon (the Planner's ``limit_distance``; `deploy.make_planner` passes the Go1's joint limits).
    The others follow the policy plan, as with ``searched_actions``; where no joint comes that near,
    the applied action is the policy plan's. None (default): off; exclusive with searched_actions."""
    action_trust_region: float | None = None
    """If set (action units): every Gaussian candidate, the elites' mean and so the applied plan stay
    within this distance, per dimension and step, of the centre plan (the noise-free cloned-policy plan
    under the target, or under the governed command): a hard bound on how far the search departs from
    the policy the model was trained on, where ``action_prior`` only penalizes the departure. The
    cloned-policy samples are the policy's own. None (default): off."""
    act: str = "plan"
    """What acts: 'plan' (default), the optimized plan's first action; 'policy', the cloned policy's
    action under the optimized command, pi(o; nu*): a reference governor over the policy. With
    'policy' the search is over commands alone: the cloned-policy samples (``num_policy_samples`` >= 1,
    ``num_samples`` = 0) shape nu*, and the final test compares the policy under nu* with the policy
    under the target (fallback, guards and gate as for a plan)."""
    governor_iterations: int = 0
    """With act='plan': if > 0, each call first runs this many iterations of the reference governor
    (the command alone, through the cloned-policy samples, as act='policy' searches it), then the
    action search centres on the noise-free policy plan under that command nu*: the Gaussian's start
    (``warm_start='policy'``), the action prior, the dimensions outside ``searched_actions`` /
    ``search_near_limit`` and the joints near a limit are all that plan's, and every candidate carries
    nu* in its command slots. The plan so found (governed command, searched joints) is tested against
    the policy plan under the target as usual. 0 (default): the joint search of Algorithm 1."""
    governor_elites: int = 10
    """Elite set size of the governor's iterations (of the ``num_policy_samples``); ``num_elites`` is
    the action search's."""
    sample_output: bool = False
    """Return an action sampled from N(mu, sigma) (the paper); False (default) returns the mean."""
    unroll: bool = False
    """Unroll the horizon and iteration loops (lax.scan unroll=H and N): one straight-line program
    with no device loop (a GPU while loop reads its condition back to the host every trip) and more
    fusion for XLA, at a longer compile; same numbers. For latency-bound single-robot planning."""
    compute_dtype: str = "float32"
    """The networks' weights and activations while planning: 'float32' or 'bfloat16' (the weights
    cast once per call; every network's input cast to it and its output back to float32, so the
    dreamed state, the residual dynamics update, returns and sampling stay float32)."""
    kernel: str = "xla"
    """How the dreams' networks run: 'xla' (default: XLA's matmul and elementwise kernels per layer) or
    'pallas': the cloned policy and the dynamics + reward networks as one fused Pallas kernel each per
    dreamed step (`piploco.fused_mlp`; Triton on a GPU, its slow interpreter elsewhere). Same plans up
    to the matmuls' summation order. On an H200 it is slower than 'xla' for one robot and in float32
    (session 69: 7.2 against 4.3 ms per plan at batch 1), and faster for a bfloat16 fleet in the
    resident form (``kernel_form``; session 70: 124 against 212 ms at batch 1024, 64 rows a program;
    docs/benchmarks.md, "Planner"): `fleet` sets that up."""
    kernel_rows: int = 16
    """With ``kernel='pallas'``: rows per kernel program (a power of two >= 16). 16 spreads one robot's
    ~530 rows over ~34 programs (SMs); a larger tile reads the weights fewer times per row. On an H200
    (session 57) 16 was the faster for one robot and 64 for 256 robots (level with XLA in bfloat16 only)."""
    kernel_form: str = "scratch"
    """With ``kernel='pallas'``: the fused kernels' form, 'scratch' (hidden activations through a
    per-tile scratch output), 'resident' (held in the program, the layers in pairs: no scratch; the
    fleet's, `fleet`) or 'split' (each pair of layers one kernel whose programs take a column block
    of its weights each, partial sums between the pairs: built for one robot, whose few row tiles
    otherwise each read every weight, but 9.4x slower than XLA there in float32 on an H200, session 71).
    `piploco.fused_mlp` has all three. Or 'horizon' (session 71): the dynamics and the cloned policy
    through a whole dreamed horizon in one kernel per dream (`fused_mlp.rollout`: H dependent model
    steps in one launch, each program a tile of rows through every step), the reward network after
    it on every step's rows at once, in the resident form; not yet timed on a GPU."""
    kernel_block: int = 64
    """With ``kernel='pallas'``: the side of the kernels' matmul blocks (a multiple of 64; `fused_mlp`'s
    ``block``)."""

    @property
    def fused_kernel(self) -> dict | None:
        """With ``kernel='pallas'``, `fused_mlp`'s settings (rows, block, form: what `deploy.model_fns`
        takes), else None."""
        if self.kernel != "pallas":
            return None
        return {"rows": self.kernel_rows, "block": self.kernel_block, "form": self.kernel_form}

    @classmethod
    def fleet(cls, backend: str | None = None, **overrides) -> PlannerConfig:
        """The fastest measured setting for a fleet (hundreds of robots per call) on ``backend`` ('gpu',
        'cpu' or 'tpu'; default: jax's default backend), with ``overrides`` on top. On a GPU: bfloat16
        networks on the resident fused kernels, 64 rows a
        program (`FLEET_GPU`; one H200, session 70: 8,254 against XLA bfloat16's 4,828 plans/s at
        batch 1024, and the closed-loop extreme command within the float32 planner's same-card spread;
        docs/planner.md, "Session 70"). Anywhere else the default planner: the fused kernels run in
        Pallas' slow interpreter off a GPU, and a CPU's bfloat16 matmuls are no faster."""
        if backend is None:
            import jax

            backend = jax.default_backend()
        require(
            backend in ("gpu", "cpu", "tpu"), f"PlannerConfig.fleet: backend 'gpu', 'cpu' or 'tpu', not {backend!r}"
        )
        cfg = cls(**(FLEET_GPU if backend == "gpu" else {}) | overrides)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        require(self.horizon >= 1 and self.iterations >= 1, "planner.horizon and iterations must be >= 1")
        require(self.kernel in ("xla", "pallas"), f"planner.kernel: 'xla' or 'pallas', not {self.kernel!r}")
        require(
            is_row_tile(self.kernel_rows),
            f"planner.kernel_rows must be a power of two >= 16, got {self.kernel_rows}",
        )
        require(
            self.kernel_form in PLANNER_FORMS, f"planner.kernel_form: one of {PLANNER_FORMS}, not {self.kernel_form!r}"
        )
        require(
            is_block(self.kernel_block),
            f"planner.kernel_block must be a positive multiple of {FUSED_CHUNK}, got {self.kernel_block}",
        )
        require(self.act in ("plan", "policy"), f"planner.act: 'plan' or 'policy', not {self.act!r}")
        require(
            self.governor_iterations >= 0, f"planner.governor_iterations must be >= 0, got {self.governor_iterations}"
        )
        if self.act == "plan":
            require(self.num_samples >= 1 and self.num_policy_samples >= 0, "planner sample counts must be >= 1 / >= 0")
            require(
                self.governor_iterations == 0 or self.num_policy_samples >= 1,
                "planner.governor_iterations searches the command through the policy samples: num_policy_samples "
                "must be >= 1",
            )
            require(
                self.governor_iterations == 0 or 1 <= self.governor_elites <= self.num_policy_samples,
                f"planner.governor_elites must be in 1..num_policy_samples ({self.num_policy_samples}), "
                f"got {self.governor_elites}",
            )
        else:
            require(
                self.num_samples == 0 and self.num_policy_samples >= 1,
                "planner.act='policy' searches commands through the policy samples alone: num_samples must be 0 "
                "(--samples 0) and num_policy_samples >= 1",
            )
            require(
                self.searched_actions is None
                and self.search_near_limit is None
                and self.action_trust_region is None
                and not self.sample_output
                and self.governor_iterations == 0,
                "planner.act='policy' applies pi(o; nu*): searched_actions, search_near_limit, action_trust_region, "
                "sample_output and governor_iterations (its search runs `iterations`) do not apply",
            )
        require(
            1 <= self.num_elites <= self.num_samples + self.num_policy_samples,
            f"planner.num_elites must be in 1..{self.num_samples + self.num_policy_samples}, got {self.num_elites}",
        )
        require(0 < self.gamma <= 1 and 0 <= self.momentum <= 1, "planner.gamma in (0, 1], momentum in [0, 1]")
        require(self.temperature > 0 and self.constraint_weight >= 0, "planner.temperature > 0, constraint_weight >= 0")
        require(0 < self.min_std <= self.max_std, "planner.min_std must be in (0, max_std]")
        require(self.init_std > 0 and self.command_std >= 0 and self.policy_noise >= 0, "planner stds must be >= 0")
        require(
            self.warm_start in ("policy", "shift"), f"planner.warm_start: 'policy' or 'shift', not {self.warm_start!r}"
        )
        require(
            self.compute_dtype in ("float32", "bfloat16"),
            f"planner.compute_dtype: 'float32' or 'bfloat16', not {self.compute_dtype!r}",
        )
        require(
            self.command_weight >= 0
            and self.trust_region >= 0
            and self.action_prior >= 0
            and self.model_error_gate >= 0
            and self.constraint_offset >= 0,
            "planner.command_weight, action_prior, trust_region, model_error_gate and constraint_offset must be >= 0",
        )
        require(
            self.tilt_guard is None or math.isfinite(self.tilt_guard),
            f"planner.tilt_guard must be None or finite, got {self.tilt_guard}",
        )
        require(
            not self.guard_samples or self.tilt_guard is not None, "planner.guard_samples needs tilt_guard (the margin)"
        )
        require(
            self.tilt_gate is None or (math.isfinite(self.tilt_gate) and self.tilt_gate > 0),
            f"planner.tilt_gate must be None or a finite angle > 0 (rad), got {self.tilt_gate}",
        )
        require(
            self.searched_actions is None
            or (
                len(self.searched_actions) > 0
                and all(int(i) == i and i >= 0 for i in self.searched_actions)
                and len(set(self.searched_actions)) == len(self.searched_actions)
            ),
            f"planner.searched_actions must be None or distinct indices >= 0, got {self.searched_actions}",
        )
        require(
            self.search_near_limit is None or (math.isfinite(self.search_near_limit) and self.search_near_limit > 0),
            f"planner.search_near_limit must be None or a finite distance > 0, got {self.search_near_limit}",
        )
        require(
            self.action_trust_region is None
            or (math.isfinite(self.action_trust_region) and self.action_trust_region > 0),
            f"planner.action_trust_region must be None or a finite distance > 0, got {self.action_trust_region}",
        )
        require(
            self.search_near_limit is None or self.searched_actions is None,
            "planner.search_near_limit and searched_actions are exclusive (both choose the searched dimensions)",
        )
        require(
            len(self.command_low) == 3 and len(self.command_high) == 3,
            "planner.command_low / command_high need 3 values (vx, vy, wz)",
        )
        require(
            all(lo < hi for lo, hi in zip(self.command_low, self.command_high)),
            f"planner.command_low {self.command_low} must be below command_high {self.command_high}",
        )

    def check_target(self, target: Sequence[float]) -> None:
        """A target command must sit strictly inside the command bounds (a clipped bound biases nu)."""
        t = np.asarray(target, np.float64).reshape(-1)
        lo, hi = np.asarray(self.command_low), np.asarray(self.command_high)
        require(
            t.shape == (3,) and bool(np.all((t > lo) & (t < hi))),
            f"target command {t.tolist()} must lie strictly inside the planner's command bounds "
            f"{list(self.command_low)} .. {list(self.command_high)}",
        )


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation of a run directory's latest checkpoint."""

    run_dir: str = "runs/paper"
    """The training run (config.json and checkpoints/)."""
    num_envs: int = 1024
    """Robots rolled out in MJX."""
    seconds: float = 20.0
    """Rollout length (s)."""
    terrain: Literal["train", "flat"] = "flat"
    """'flat' ground, or the terrain the run trained on."""
    randomization: Literal["train", "off"] = "train"
    """Keep the run's domain randomization and pushes, or evaluate on nominal dynamics."""
    settle_s: float = 1.0
    """Seconds after a new xy command left out of the tracking errors."""
    seed: int = 1
    """Evaluation seed (commands, spawns, noise)."""
    video: str = ""
    """Write a video (.mp4 or .gif) of the first robots; empty for none."""
    video_robots: int = 2
    """Robots side by side in the video."""
    video_seconds: float = 6.0
    """Length of the video (s)."""
    seed_index: int = 0
    """Which seed of a run that trained several side by side (``num_seeds``) to evaluate."""
    solver_iterations: int = 0
    """Newton iterations of the MJX rollout's physics (0: the run's own ``env.solver_iterations``), to
    judge a policy under a cheaper or a more converged solve than it trained with."""
    sim2sim: bool = False
    """Also run the policy in MuJoCo's C engine (one robot, flat, nominal dynamics)."""
    sim2sim_episodes: int = 4
    """Episodes for sim2sim (each of ``seconds``, a fresh command every resample_time)."""
    sim2sim_physics: Literal["full", "run"] = "full"
    """The C model's physics. 'full': the joints' dry friction and hard limits on and MuJoCo's own
    converged solve (``piploco.evaluate.FULL_SOLVER``: 100 Newton and 50 line-search iterations, tolerance 1e-8),
    whatever the run trained with, so that a policy trained on a cheaper model (``env.solver_iterations``,
    ``joint_frictionloss``, ``joint_limits``) is judged on the full one; 'run': the MJX rollout's (the run's, or
    ``solver_iterations``)."""
    sim2sim_terrain: Literal["flat", "train"] = "flat"
    """The C model's ground: 'flat', or the heightfield the run trained on (its ``env.terrain``), every
    episode on one tile: row ``sim2sim_level``, a random column (terrain type), spawned by the env's rule
    (``reset_xy``, ``reset_yaw``), a fall judged on that terrain."""
    sim2sim_level: int = -1
    """With ``sim2sim_terrain='train'``: the terrain row (difficulty level) of every episode; -1 draws one
    per episode from all rows."""
    json: str = ""
    """Write the figures to this JSON file too."""

    def validate(self) -> None:
        require(self.num_envs >= 1, f"num_envs must be >= 1, got {self.num_envs}")
        require(
            self.sim2sim_terrain in ("flat", "train"),
            f"sim2sim_terrain must be 'flat' or 'train', got {self.sim2sim_terrain!r}",
        )
        require(self.sim2sim_level >= -1, f"sim2sim_level must be a terrain row or -1, got {self.sim2sim_level}")
        require(self.seconds > 0 and self.video_seconds > 0, "seconds and video_seconds must be > 0")
        require(self.settle_s >= 0, f"settle_s must be >= 0, got {self.settle_s}")
        require(self.sim2sim_episodes >= 1, "sim2sim_episodes must be >= 1")
        require(self.seed_index >= 0, f"seed_index must be >= 0, got {self.seed_index}")
        require(
            self.solver_iterations >= 0, f"solver_iterations must be >= 0 (0: the run's), got {self.solver_iterations}"
        )
        require(
            self.sim2sim_physics in ("full", "run"),
            f"sim2sim_physics must be 'full' or 'run', got {self.sim2sim_physics!r}",
        )
        if self.video:
            require(1 <= self.video_robots <= self.num_envs, "video_robots must be in 1..num_envs")
            require(
                Path(self.video).suffix.lower() in (".mp4", ".gif"), f"video must end in .mp4 or .gif: {self.video}"
            )
            require(Path(self.video).absolute().parent.is_dir(), f"folder of {self.video} does not exist")
        require(run_path(self.run_dir).is_dir(), f"run directory {self.run_dir} does not exist")
