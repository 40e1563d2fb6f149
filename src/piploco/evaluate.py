"""``python -m piploco.evaluate RUN_DIR``: how well a trained policy walks, in MJX and in MuJoCo C.

Figures (every robot drives its own random commands from the config's initial ranges, resampled
every ``commands.resample_time``; steps within ``settle_s`` of a new xy command are left out of the
tracking errors, and so are steps that end an episode):

* ``lin_rmse``: sqrt(mean |v_xy - cmd_xy|^2) of the base-frame velocity (m/s);
* ``yaw_rmse``: sqrt(mean (w_z - cmd_wz)^2) (rad/s);
* ``trunk_rate_rms``: sqrt(mean (w_x^2 + w_y^2)), the trunk's roll and pitch rates in the base frame
  (rad/s), over the same steps: how much the trunk rocks;
* ``fall_rate``: fraction of robots that fell (trunk/hip contact, tilt or height) at least once in
  the rollout (default 20 s, one episode);
* ``terrain_level``: mean terrain row of the robots during the rollout; and, for a run with a
  terrain curriculum, ``training_terrain_level``, the curriculum's mean level in the checkpoint.

``--sim2sim`` runs the same policy on the same MJCF in MuJoCo's C engine (``mujoco.mj_step``, one
robot on flat ground, CPU, nominal dynamics) and reports the same tracking and fall figures;
``--sim2sim-terrain train`` puts it on the run's training heightfield instead, each episode on one tile
(row ``--sim2sim-level``, or a random row; a random column), its falls judged over that terrain. By default
(``--sim2sim-physics full``) the C model has the full physics whatever the run trained with: the joints'
dry friction and hard limits and MuJoCo's own converged solve (``FULL_SOLVER``), so that a policy trained
on a cheaper MJX model is judged on the full one; ``--sim2sim-physics run`` keeps the run's settings.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from piploco import terrain as terrain_lib
from piploco.checkpoint import Checkpointer, CheckpointError, load_policy, read_config, restore_abstract
from piploco.config import ConfigError, EvalConfig, RandomizationConfig, TerrainConfig, TrainConfig, cli
from piploco.env import Go1Env, yaw_of
from piploco.go1 import constants as C
from piploco.go1 import control
from piploco.policy import Policy
from piploco.trainer import Trainer

# MuJoCo's own solver defaults (mjOption: 100 Newton iterations, 50 line-search iterations; its
# tolerance, 1e-8, ends the solve once converged), the "full" C model of --sim2sim.
FULL_SOLVER = {"solver_iterations": 100, "ls_iterations": 50}


def sim2sim_env_config(cfg, physics: str, terrain: TerrainConfig | None = None):
    """The env config of the sim2sim's C model: flat ground (or ``terrain``, the run's own), and under
    ``physics='full'`` the full physics (joint dry friction, joint limits, ``FULL_SOLVER``) whatever ``cfg``
    trained with."""
    cfg = dataclasses.replace(cfg, terrain=terrain or TerrainConfig(kind="flat"))
    if physics == "full":
        cfg = dataclasses.replace(cfg, joint_frictionloss=True, joint_limits=True, **FULL_SOLVER)
    return cfg


def eval_train_config(config: TrainConfig, ev: EvalConfig) -> TrainConfig:
    """The run's config with the evaluation's robots, terrain and randomization."""
    env = config.env
    if ev.terrain == "flat":
        env = dataclasses.replace(env, terrain=TerrainConfig(kind="flat"))
    if ev.randomization == "off":
        env = dataclasses.replace(env, randomization=RandomizationConfig(enabled=False))
    commands = dataclasses.replace(env.commands, curriculum=False)
    env = dataclasses.replace(env, commands=commands, auto_reset=True)
    if ev.solver_iterations:
        env = dataclasses.replace(env, solver_iterations=ev.solver_iterations)
    # One minibatch: evaluation never updates, and any robot count must pass the PPO config's checks.
    ppo = dataclasses.replace(config.ppo, num_envs=ev.num_envs, num_minibatches=1)
    return dataclasses.replace(config, env=env, ppo=ppo)


def make_rollout(env: Go1Env, policy: Policy, weights: dict, steps: int, settle_steps: int, record: int = 0):
    """A jitted ``rollout(key) -> (sums, qpos [T, record, nq])`` of the deterministic policy."""
    act = policy.make_act(**weights)
    n = policy.config.ppo.num_envs

    def run(key):
        k_reset, key = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(k_reset, n))

        def step(carry, _):
            state, since, fell = carry
            cmd = state.task.command
            nxt = jax.vmap(env.step)(state, act(state.obs, key))
            changed = jnp.any(jnp.abs(nxt.task.command[:, :2] - cmd[:, :2]) > 1e-6, -1) | (nxt.info["first_step"] > 0)
            valid = (since >= settle_steps) & (nxt.done == 0)
            vel = nxt.obs["velocity"]
            ang = nxt.pipeline_state.qvel[:, 5]
            lin_err = jnp.sum(jnp.square(vel[:, :2] - cmd[:, :2]), -1)
            yaw_err = jnp.square(ang - cmd[:, 2])
            rate = jnp.sum(jnp.square(nxt.pipeline_state.qvel[:, 3:5]), -1)  # roll and pitch rates (base frame)
            out = {
                "lin_sq": jnp.sum(lin_err * valid),
                "yaw_sq": jnp.sum(yaw_err * valid),
                "rate_sq": jnp.sum(rate * valid),
                "count": jnp.sum(valid),
                "level": jnp.mean(nxt.metrics["terrain_level"]),
                "nan": jnp.sum(nxt.metrics["nan_resets"]),
            }
            fell = fell | (nxt.metrics["episode/fall"] > 0)
            since = jnp.where(changed, 0, since + 1)
            return (nxt, since, fell), (out, nxt.pipeline_state.qpos[:record])

        init = (state, jnp.zeros(n, jnp.int32), jnp.zeros(n, bool))
        (_, _, fell), (per_step, qpos) = jax.lax.scan(step, init, None, length=steps)
        sums = {k: jnp.sum(v) for k, v in per_step.items() if k != "level"}
        sums["level"] = jnp.mean(per_step["level"])
        sums["falls"] = jnp.sum(fell)
        return sums, qpos

    return jax.jit(run)


def figures(sums: dict, num_envs: int) -> dict:
    count = max(float(sums["count"]), 1.0)
    return {
        "lin_rmse": float(np.sqrt(float(sums["lin_sq"]) / count)),
        "yaw_rmse": float(np.sqrt(float(sums["yaw_sq"]) / count)),
        "trunk_rate_rms": float(np.sqrt(float(sums["rate_sq"]) / count)),
        "fall_rate": float(sums["falls"]) / num_envs,
        "terrain_level": float(sums["level"]),
        "nan_resets": int(sums["nan"]),
        "tracked_steps": int(count),
    }


class Sim2Sim:
    """The policy on the same MJCF in MuJoCo's C engine: one robot, nominal dynamics, on flat ground or
    (``terrain``: the run's ``env.terrain``) its training heightfield, each episode on one tile of row
    ``level`` (-1: a random row per episode) and a random column."""

    def __init__(
        self,
        policy: Policy,
        weights: dict,
        physics: str = "full",
        terrain: TerrainConfig | None = None,
        level: int = -1,
    ):
        cfg = policy.config.env
        self.env = Go1Env(sim2sim_env_config(cfg, physics, terrain))
        self.cfg = self.env.config
        self.rows, self.cols = self.env.terrain.origins.shape[:2]  # the tiles (one on flat ground)
        if level >= self.rows:
            raise ConfigError(
                f"sim2sim_level {level} is past the terrain's {self.rows} rows (0..{self.rows - 1}, or -1)"
            )
        self.level = level
        self.model = self.env.mj_model
        self.data = mujoco.MjData(self.model)
        self.act = jax.jit(policy.make_act(**weights))
        self.obs = jax.jit(self._obs)
        self.command = jax.jit(self.env.sample_command)
        self.fallen = jax.jit(self.env.fallen)
        self.ground = jax.jit(lambda xy: terrain_lib.height_at(self.env.terrain, xy))
        self.priv_size = policy.priv_size
        self.qpos: list[np.ndarray] = []

    def _place(self, key: jax.Array | None) -> float:
        """Put the robot on its episode's tile by the env's spawn rule (on flat ground: at the origin, facing
        +x, as always); returns the tile's row."""
        d = self.data
        d.qpos[2], d.qpos[3], d.qpos[7:] = C.START_HEIGHT, 1.0, C.NOMINAL_Q
        if self.cfg.terrain.kind == "flat":
            return 0.0
        k_row, k_col, k_xy, k_yaw = jax.random.split(key, 4)
        row = self.level if self.level >= 0 else int(jax.random.randint(k_row, (), 0, self.rows))
        col = int(jax.random.randint(k_col, (), 0, self.cols))
        r = self.cfg.reset_xy
        xy = np.asarray(self.env.terrain.origins[row, col][:2]) + np.asarray(
            jax.random.uniform(k_xy, (2,), minval=-r, maxval=r)
        )
        yaw = float(jax.random.uniform(k_yaw, minval=-self.cfg.reset_yaw, maxval=self.cfg.reset_yaw))
        d.qpos[:2], d.qpos[2] = xy, float(self.ground(jnp.asarray(xy, jnp.float32))) + C.START_HEIGHT
        d.qpos[3:7] = np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)
        return float(row)

    def _obs(self, qpos, qvel, command, last_action):
        o, rot = self.env.noise_free_obs(qpos, qvel, command, last_action)
        return o, rot.T @ qvel[:3], yaw_of(rot)

    def episode(self, key: jax.Array, steps: int, settle_steps: int, record: bool = False) -> dict:
        cfg, m, d = self.cfg, self.model, self.data
        mujoco.mj_resetData(m, d)
        if cfg.terrain.kind == "flat":  # at the origin, facing +x: the key (so the commands) as always
            row = self._place(None)
        else:
            key, k_place = jax.random.split(key)
            row = self._place(k_place)
        mujoco.mj_forward(m, d)
        vx_range = jnp.asarray(cfg.commands.vx_range, jnp.float32)
        resample = max(int(round(cfg.commands.resample_time / cfg.dt)), 1)
        last_action = np.zeros(C.NUM_JOINTS, np.float32)
        history = np.zeros((cfg.history_len, cfg.obs_size), np.float32)
        lin_sq = yaw_sq = rate_sq = 0.0
        count, since, fell = 0, 0, False
        for t in range(steps):
            if t % resample == 0:
                key, k = jax.random.split(key)
                command, heading = (np.asarray(x) for x in self.command(k, vx_range))
                since = 0
            o, _, yaw = (np.asarray(x) for x in self.obs(d.qpos, d.qvel, command, last_action))
            if cfg.commands.heading_command:
                command = command.copy()
                command[2] = control.heading_yaw_rate(heading, yaw)
                o = np.asarray(self.obs(d.qpos, d.qvel, command, last_action)[0])
            history = control.push_history(history, o, reset=t == 0)
            obs = {
                "state": o[None],
                "history": history[None],
                "privileged_state": np.zeros((1, self.priv_size), np.float32),
                "velocity": np.zeros((1, 3), np.float32),
            }
            action = np.clip(np.asarray(self.act(obs, key))[0], -cfg.clip_actions, cfg.clip_actions)
            target = control.joint_targets(action, cfg.action_scale)
            for _ in range(cfg.substeps):
                d.ctrl[:] = control.pd_torque(target, d.qpos[7:], d.qvel[6:], cfg.kp, cfg.kd)
                mujoco.mj_step(m, d)
            last_action = action.astype(np.float32)
            if record:
                self.qpos.append(d.qpos.copy())
            _, vel, _ = (np.asarray(x) for x in self.obs(d.qpos, d.qvel, command, last_action))
            if not np.all(np.isfinite(d.qpos)) or bool(self.fallen(jnp.asarray(d.qpos, jnp.float32))):
                fell = True
                break
            if since >= settle_steps:
                lin_sq += float(np.sum((vel[:2] - command[:2]) ** 2))
                yaw_sq += float((d.qvel[5] - command[2]) ** 2)
                rate_sq += float(np.sum(d.qvel[3:5] ** 2))
                count += 1
            since += 1
        return {
            "lin_sq": lin_sq,
            "yaw_sq": yaw_sq,
            "rate_sq": rate_sq,
            "count": count,
            "falls": int(fell),
            "level": row,
            "nan": 0,
        }


def training_terrain_level(run_dir: str, config: TrainConfig) -> float | None:
    """The terrain curriculum's mean level in the latest training checkpoint (None on flat ground).

    A run directory holding only the policy part of its checkpoints (a copied-out policy) falls back
    to the level its ``summary.json`` logged at the last iteration."""
    if config.env.terrain.kind == "flat" or not config.env.terrain.curriculum:
        return None
    with Checkpointer(run_dir) as ckpt:
        step = ckpt.latest_step()
        if step is not None and not (ckpt.run_dir / "checkpoints" / str(step) / "state").exists():
            summary = ckpt.run_dir / "summary.json"
            final = json.loads(summary.read_text()).get("final", {}) if summary.exists() else {}
            return final.get("terrain_level")
        trainer = Trainer(config)
        abstract = restore_abstract(trainer, config)
        ts = ckpt.restore_state(abstract)
    return float(np.mean(np.asarray(ts.env_state.task.level)))


def evaluate(ev: EvalConfig) -> dict:
    ev.validate()
    saved = read_config(ev.run_dir)
    policy, weights = load_policy(ev.run_dir, lambda c: eval_train_config(c, ev), ev.seed_index)
    sim = None
    if ev.sim2sim:  # built first: a bad terrain or row stops in one line before anything compiles
        if ev.sim2sim_terrain == "train" and saved.env.terrain.kind == "flat":
            raise ConfigError(f"sim2sim_terrain 'train': {ev.run_dir} trained on flat ground")
        terrain = saved.env.terrain if ev.sim2sim_terrain == "train" else None
        sim = Sim2Sim(policy, weights, ev.sim2sim_physics, terrain, ev.sim2sim_level)
    env = Go1Env(policy.config.env)
    dt = env.dt
    steps = max(int(round(ev.seconds / dt)), 1)
    settle = int(round(ev.settle_s / dt))
    record = ev.video_robots if ev.video else 0
    sums, qpos = make_rollout(env, policy, weights, steps, settle, record)(jax.random.PRNGKey(ev.seed))
    out = {"mjx": figures(jax.device_get(sums), ev.num_envs)}
    out["mjx"]["robots"], out["mjx"]["seconds"] = ev.num_envs, ev.seconds
    out["mjx"]["solver_iterations"] = policy.config.env.solver_iterations
    level = training_terrain_level(ev.run_dir, saved)
    if level is not None:
        out["training_terrain_level"] = level
    if ev.video:
        from piploco.render import render_rollout

        keep = min(int(round(ev.video_seconds / dt)), steps)
        render_rollout(env.mj_model, np.asarray(qpos)[:keep], ev.video, dt, every=2)
        out["video"] = ev.video
    if sim is not None:
        keys = jax.random.split(jax.random.PRNGKey(ev.seed + 1), ev.sim2sim_episodes)
        eps = [sim.episode(k, steps, settle) for k in keys]
        total = {k: sum(e[k] for e in eps) for k in eps[0]}
        total["level"] = total["level"] / len(eps)  # the mean row
        out["sim2sim"] = figures(total, ev.sim2sim_episodes)
        out["sim2sim"]["episodes"] = ev.sim2sim_episodes
        out["sim2sim"]["physics"] = ev.sim2sim_physics
        out["sim2sim"]["terrain"] = ev.sim2sim_terrain
        opt = sim.model.opt
        out["sim2sim"]["solver_iterations"], out["sim2sim"]["ls_iterations"] = (
            int(opt.iterations),
            int(opt.ls_iterations),
        )
        if ev.sim2sim_terrain == "flat":
            del out["sim2sim"]["terrain_level"]
        else:
            out["sim2sim"]["level"] = ev.sim2sim_level  # the row asked (-1: a random row per episode)
    out["config"] = dataclasses.asdict(ev)
    out["config"]["run_num_seeds"] = saved.num_seeds
    if ev.json:
        Path(ev.json).write_text(json.dumps(out, indent=2))
    return out


def print_figures(out: dict) -> None:
    rows = []
    for name in ("mjx", "sim2sim"):
        if name in out:
            f = out[name]
            label = name if name == "mjx" else f"sim2sim ({f.get('physics', 'run')} physics)"
            rows.append(
                f"{label:8s} lin RMSE {f['lin_rmse']:.3f} m/s  yaw RMSE {f['yaw_rmse']:.3f} rad/s  "
                f"trunk rate {f['trunk_rate_rms']:.3f} rad/s  fall rate {100 * f['fall_rate']:.1f} %"
                + (f"  level {f['terrain_level']:.2f}" if name == "mjx" else "")
            )
    if "training_terrain_level" in out:
        rows.append(f"training curriculum mean terrain level {out['training_terrain_level']:.2f}")
    print("\n".join(rows))


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and not argv[0].startswith("-"):
        argv = ["--run-dir", argv[0], *argv[1:]]
    try:
        ev = cli(
            EvalConfig,
            args=argv,
            description="Evaluate a piploco run's latest checkpoint: python -m piploco.evaluate RUN_DIR [OPTIONS].",
        )
        out = evaluate(ev)
    except (ConfigError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print_figures(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
