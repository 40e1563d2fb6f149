"""The paper's closed-loop experiments: planner vs cloned policy vs expert actor.

    python experiments/extreme_command.py RUN_DIR [--target 2 2 0.5] [--terrain flat|step_down]
        [--robots 16] [--seconds 10] [--out DIR] [--samples 500 --iterations 6 --horizon 10]

* extreme command (default): target vx = 2, vy = 2 m/s, wz = 0.5 rad/s for 10 s on flat ground;
* nominal command: ``--target 1 0 0``;
* step-down (the paper's Fig. 5, in simulation): ``--terrain step_down --target 1 0 0 --seconds 6``,
  a 0.45 m drop 1 m ahead of every robot (all face +x);
* ``--command-ramp R``: every controller gets the target through a slew-rate limit of R per second
  and axis from rest (`deploy.rate_limited`), a command filter in front of each, so that the
  controllers still compare under equal commands;
* ``--perturb EPS --perturb-seed S [S ...]``: EPS * N(0, 1) added to every action (a key of its own, the
  spawns unchanged), for the spread of a figure over runs that differ in nothing that matters
  (`experiments/noise_floor.py`); several seeds run one after another on one compiled program (the seed
  is an argument of it), each written as ``<tag>_<S>``.

Runs a trained NLM run's robots in closed loop (nominal dynamics, the run's noise) under the
constrained MPPI planner (Table I sizes; joint limits with a 0.1 rad margin and |roll|, |pitch|
<= 0.3 rad as constraints; command samples clipped to +-2.5, +-2.5, +-1.5, strictly around the
target), the Dreamer's cloned policy alone, and the PPO expert actor. Writes ``<tag>.json`` (per
controller: achieved velocities over the last half, optimized commands, roll/pitch extremes,
steps near a joint limit, falls, survival for the step-down, the planner's diagnostics, and the
commands the model was trained on; the planner's settings as ``planner_config``) and ``<tag>.png``.
A bad run directory or checkpoint gives one line and exit code 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from piploco.checkpoint import CheckpointError, load_policy, read_config
from piploco.config import PLANNER_FORMS, ConfigError, RandomizationConfig, TerrainConfig, run_path
from piploco.deploy import (
    Controller,
    cloned_policy_controller,
    closed_loop,
    deployment_config,
    expert_controller,
    layout_of,
    make_planner,
    planner_controller,
    rate_limited,
)
from piploco.env import Go1Env
from piploco.go1.constants import JOINT_NAMES, JOINT_RANGE
from piploco.planner import PlannerConfig, joint_position_limits, roll_pitch_bounds

TARGET = (2.0, 2.0, 0.5)


def summarize(rec: dict, dt: float) -> dict:
    rec = {k: np.asarray(v) for k, v in rec.items()}
    half = rec["velocity"].shape[0] // 2
    q = rec["q"]
    lo, hi = JOINT_RANGE[:, 0], JOINT_RANGE[:, 1]
    margin = np.minimum(q - lo, hi - q)  # [T, n, 12] distance to the nearest limit
    return {
        "vx_vy_wz_last_half": [
            float(rec["velocity"][half:, :, 0].mean()),
            float(rec["velocity"][half:, :, 1].mean()),
            float(rec["yaw_rate"][half:].mean()),
        ],
        "command_mean": rec["command"].reshape(-1, 3).mean(0).tolist(),
        "max_abs_roll": float(np.abs(rec["roll"]).max()),
        "max_abs_pitch": float(np.abs(rec["pitch"]).max()),
        # Each robot's peak over the run, then the median over robots: the peak without one robot's outlier.
        "median_robot_max_abs_roll": float(np.median(np.abs(rec["roll"]).max(0))),
        "median_robot_max_abs_pitch": float(np.median(np.abs(rec["pitch"]).max(0))),
        # The same peaks over the last half (the window of the velocities): steady gait, the start-up aside.
        "max_abs_roll_last_half": float(np.abs(rec["roll"][half:]).max()),
        "max_abs_pitch_last_half": float(np.abs(rec["pitch"][half:]).max()),
        "rms_roll": float(np.sqrt(np.mean(rec["roll"] ** 2))),
        "rms_pitch": float(np.sqrt(np.mean(rec["pitch"] ** 2))),
        "min_joint_margin_rad": float(margin.min()),
        "steps_within_0.1rad_of_a_limit": float(np.mean(margin.min(-1) < 0.1)),
        # Which joints are near a limit: the share of robot-steps each one is within 0.1 rad of one.
        "steps_within_0.1rad_per_joint": dict(zip(JOINT_NAMES, np.mean(margin < 0.1, (0, 1)).round(4).tolist())),
        "falls": int(rec["fall"].sum()),
        "mean_reward": float(rec["reward"].mean() / dt),
    }


def plot(records: dict, dt: float, path: Path, target=TARGET) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    for name, rec in records.items():
        t = np.arange(rec["roll"].shape[0]) * dt
        ax[0, 0].plot(t, np.abs(np.asarray(rec["roll"])).max(1), label=f"{name} max |roll|")
        ax[0, 0].plot(t, np.abs(np.asarray(rec["pitch"])).max(1), "--", label=f"{name} max |pitch|")
        ax[0, 1].plot(t, np.asarray(rec["velocity"])[:, 0, 0], label=f"{name} vx")
        ax[0, 1].plot(t, np.asarray(rec["velocity"])[:, 0, 1], "--", label=f"{name} vy")
        if name == "planner":
            for i, c in enumerate("xyz"):
                ax[1, 0].plot(t, np.asarray(rec["command"])[:, 0, i], label=f"optimized cmd {c}")
        q = np.asarray(rec["q"])[:, 0]
        margin = np.minimum(q - JOINT_RANGE[:, 0], JOINT_RANGE[:, 1] - q)
        j = int(np.argmin(margin.min(0)))
        ax[1, 1].plot(t, q[:, j], label=f"{name} joint {j}")
    for v in target:
        ax[1, 0].axhline(v, color="k", lw=0.5, ls=":")
    for limit in JOINT_RANGE[j]:  # the limits of the last controller's nearest joint
        ax[1, 1].axhline(limit, color="r", lw=0.5)
    ax[0, 0].axhline(0.3, color="r", lw=0.5)
    ax[0, 0].axhline(-0.3, color="r", lw=0.5)
    titles = [
        "max over robots of |roll| / |pitch| (rad), bound 0.3",
        "base velocity (m/s), robot 0",
        "planner's commands",
        "joint nearest a limit",
    ]
    for a, title in zip(ax.flat, titles):
        a.set_title(title)
        a.legend(fontsize=7)
    for a in ax[1]:
        a.set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def deployed(terrain: str = "flat", step_height: float = 0.45):
    """A run's config as the experiments deploy it: flat ground or the step-down, nominal dynamics (no
    randomization), the deployment settings of `deploy.deployment_config`."""

    def deploy(cfg):
        if terrain == "step_down":
            ground = TerrainConfig(kind="step_down", step_height=step_height, curriculum=False)
            env = dataclasses.replace(cfg.env, terrain=ground, reset_yaw=0.0, reset_xy=0.3, reset_base_vel=0.1)
        else:
            env = dataclasses.replace(cfg.env, terrain=TerrainConfig(kind="flat"))
        env = dataclasses.replace(env, randomization=RandomizationConfig(enabled=False))
        return dataclasses.replace(cfg, env=deployment_config(env))

    return deploy


def joint_indices(names) -> tuple[int, ...]:
    """Action indices (the env's joint order) of joint names and groups: hip / thigh / calf, FR / FL / RR / RL."""
    out = set()
    for name in names:
        hits = {i for i, j in enumerate(JOINT_NAMES) if name in (j, *j.split("_")[:2])}
        if not hits:
            raise ConfigError(f"--searched-joints: {name!r} is no joint or group of {list(JOINT_NAMES)}")
        out |= hits
    return tuple(sorted(out))


def perturbed(controller: Controller, eps: float, seed: int) -> Controller:
    """``controller`` with eps * N(0, 1) added to each action, drawn from its step key folded with ``seed``
    (the controller itself still gets the same keys): a physically negligible perturbation whose only
    effect is to change the floating-point path, so that repeated runs measure how much a closed-loop
    figure moves between runs that differ by nothing that matters (the noise floor of a comparison)."""

    def act(carry, obs, target, key):
        action, command, carry, extras = controller.act(carry, obs, target, key)
        noise = eps * jax.random.normal(jax.random.fold_in(key, 1_000_003 + seed), action.shape)
        return action + noise, command, carry, extras

    return Controller(controller.init, act)


def trained_commands(run_dir: str, cfg) -> dict:
    """What the model was trained on: the command ranges and the curriculum's final vx bound."""
    out = {k: list(getattr(cfg.env.commands, k)) for k in ("vx_range", "vy_range", "wz_range")}
    out["curriculum"] = cfg.env.commands.curriculum
    summary = run_path(run_dir) / "summary.json"
    if summary.is_file():
        final = json.loads(summary.read_text()).get("final", {})
        if "command_vx_max" in final:
            out["final_command_vx_max"] = final["command_vx_max"]
    return out


def diagnostics(rec: dict) -> dict:
    """The planner's per-call diagnostics averaged over robots and steps."""
    out = {}
    for k, v in rec.items():
        if k.startswith("plan/"):
            out[k[5:] + "_mean"] = float(np.mean(np.asarray(v, np.float32)))
    if "plan/model_error" in rec:  # its spread, to set model_error_gate from
        err = np.asarray(rec["plan/model_error"], np.float32)[1:]
        out["model_error_p50_p90_p99_max"] = [float(x) for x in np.percentile(err, [50, 90, 99, 100])]
    return out


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("--target", type=float, nargs=3, default=list(TARGET), metavar=("VX", "VY", "WZ"))
    ap.add_argument("--terrain", choices=["flat", "step_down"], default="flat")
    ap.add_argument("--step-height", type=float, default=0.45)
    ap.add_argument("--robots", type=int, default=16)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--samples", type=int, default=500)
    ap.add_argument("--policy-samples", type=int, default=30)
    ap.add_argument("--elites", type=int, default=60)
    ap.add_argument("--iterations", type=int, default=6)
    ap.add_argument("--horizon", type=int, default=10)
    ap.add_argument("--fallback-margin", type=float, default=0.0)
    ap.add_argument("--command-weight", type=float, default=1.0)
    ap.add_argument("--warm-start", choices=["policy", "shift"], default="policy")
    ap.add_argument("--init-std", type=float, default=PlannerConfig.init_std)
    ap.add_argument("--action-prior", type=float, default=PlannerConfig.action_prior)
    ap.add_argument(
        "--model-error-gate",
        type=float,
        default=0.004,
        help="fall back to the policy where the last one-step prediction's MSE exceeds this (0: off); 0.004 "
        "sits between the median (0.0016) and the 90th percentile (0.006) measured on the shared checkpoint",
    )
    ap.add_argument("--feasible-only", action="store_true", help="apply only plans within the constraint budget")
    ap.add_argument(
        "--constraint-offset",
        type=float,
        default=1.0,
        help="offset-free constraints: add this times the last one-step prediction error to every dreamed state "
        "(0: off); 1 is the offset-free MPC estimate, measured on the shared checkpoint in docs/planner.md",
    )
    ap.add_argument(
        "--command-ramp",
        type=float,
        default=0.0,
        help="ramp every controller's target from rest at this rate (command units per second: m/s^2, rad/s^2); 0: off",
    )
    ap.add_argument(
        "--tilt-guard",
        type=float,
        default=None,
        help="apply a plan only if its dreamed peak abs roll and pitch exceed the policy plan's by at most this "
        "(rad; a negative margin asks for a peak that much below the policy plan's; not given: off)",
    )
    ap.add_argument(
        "--tilt-gate",
        type=float,
        default=None,
        help="the policy acts wherever the observed abs roll or pitch exceeds this (rad; PlannerConfig.tilt_gate; "
        "not given: off)",
    )
    ap.add_argument(
        "--guard-samples",
        action="store_true",
        help="with --tilt-guard: rank every candidate by the guard too (its excess counts as a violation)",
    )
    ap.add_argument(
        "--searched-joints",
        nargs="+",
        default=None,
        help="the joints the planner's search varies, by name (FR_calf_joint) or group (hip, thigh, calf, "
        "FR, FL, RR, RL); the others follow the cloned-policy plan (PlannerConfig.searched_actions; default: all)",
    )
    ap.add_argument(
        "--search-near-limit",
        type=float,
        default=None,
        help="search, per call, only the joints the policy plan's dream brings within this distance (rad) of a "
        "limit; the others follow the cloned-policy plan (PlannerConfig.search_near_limit; not given: off)",
    )
    ap.add_argument(
        "--action-trust-region",
        type=float,
        default=None,
        help="keep the searched actions within this distance (action units, per joint and step) of the centre "
        "plan, the cloned policy's (PlannerConfig.action_trust_region; not given: off)",
    )
    ap.add_argument(
        "--act",
        choices=["plan", "policy"],
        default=PlannerConfig.act,
        help="what acts: the optimized plan's first action, or the cloned policy under the optimized command "
        "(a reference governor; PlannerConfig.act)",
    )
    ap.add_argument(
        "--governor-iterations",
        type=int,
        default=PlannerConfig.governor_iterations,
        help="with --act plan: first search the command alone for this many iterations (the governor), then "
        "search the actions around the cloned policy under that command (PlannerConfig.governor_iterations; 0: off)",
    )
    ap.add_argument(
        "--governor-elites",
        type=int,
        default=PlannerConfig.governor_elites,
        help="the governor iterations' elites (PlannerConfig.governor_elites)",
    )
    ap.add_argument(
        "--planner-dtype",
        choices=["float32", "bfloat16"],
        default="float32",
        help="the planner's networks' weights and activations (PlannerConfig.compute_dtype)",
    )
    ap.add_argument(
        "--planner-kernel",
        choices=["xla", "pallas"],
        default="xla",
        help="how the planner's networks run: XLA's kernels or one fused Pallas kernel per network stack "
        "and dreamed step (PlannerConfig.kernel)",
    )
    ap.add_argument(
        "--planner-rows",
        type=int,
        default=PlannerConfig.kernel_rows,
        help="with --planner-kernel pallas: rows per kernel program (PlannerConfig.kernel_rows)",
    )
    ap.add_argument(
        "--planner-kernel-form",
        choices=PLANNER_FORMS,
        default=PlannerConfig.kernel_form,
        help="with --planner-kernel pallas: the fused kernels' form (PlannerConfig.kernel_form)",
    )
    ap.add_argument(
        "--planner-block",
        type=int,
        default=PlannerConfig.kernel_block,
        help="with --planner-kernel pallas: the kernels' matmul block side (PlannerConfig.kernel_block)",
    )
    ap.add_argument("--max-roll-pitch", type=float, default=0.3, help="the roll / pitch constraint bound (rad)")
    ap.add_argument(
        "--max-pitch", type=float, default=None, help="a separate pitch bound (rad; default: --max-roll-pitch)"
    )
    ap.add_argument(
        "--constraints",
        nargs="*",
        choices=["joint_limits", "roll_pitch"],
        default=["joint_limits", "roll_pitch"],
        help="the planner's constraints (every one is still measured on the real robot)",
    )
    ap.add_argument(
        "--perturb",
        type=float,
        default=0.0,
        help="add this std of Gaussian noise to every controller's actions (e.g. 1e-4, a 2.5e-5 rad joint target "
        "at the Go1's action scale): repeated runs with different --perturb-seed give a figure's noise floor",
    )
    ap.add_argument(
        "--perturb-seed",
        type=int,
        nargs="+",
        default=[0],
        help="the --perturb noise's seed (spawns stay --seed's); several run one after another on one compiled "
        "program, each written as <tag>_<seed>",
    )
    ap.add_argument("--controllers", nargs="+", default=["planner", "cloned_policy", "expert"])
    ap.add_argument("--records", default="", help="also save every controller's per-step records (.npz)")
    ap.add_argument("--seed", type=int, default=0, help="spawns, noise and the planner's samples")
    ap.add_argument("--tag", default="", help="output name (default: extreme_command / nominal_command / step_down)")
    ap.add_argument("--out", default=".")
    return ap


def main() -> None:
    args = parser().parse_args()
    try:
        run(args)
    except (CheckpointError, ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None


def checked_planner_config(args) -> PlannerConfig:
    """The run's planner settings from the parsed arguments, every argument checked (ConfigError)
    before anything loads or compiles."""
    unknown = set(args.controllers) - {"planner", "cloned_policy", "expert"}
    if unknown:
        raise ConfigError(f"unknown controllers {sorted(unknown)}")
    if not args.command_ramp >= 0:
        raise ConfigError(f"--command-ramp must be >= 0, got {args.command_ramp}")
    if not 0 <= args.perturb < float("inf"):
        raise ConfigError(f"--perturb must be a finite std >= 0, got {args.perturb}")
    if len(set(args.perturb_seed)) != len(args.perturb_seed) or min(args.perturb_seed) < 0:
        raise ConfigError(f"--perturb-seed takes distinct seeds >= 0, got {args.perturb_seed}")
    pcfg = PlannerConfig(
        horizon=args.horizon,
        iterations=args.iterations,
        num_samples=args.samples,
        num_policy_samples=args.policy_samples,
        num_elites=args.elites,
        fallback_margin=args.fallback_margin,
        command_weight=args.command_weight,
        warm_start=args.warm_start,
        init_std=args.init_std,
        action_prior=args.action_prior,
        model_error_gate=args.model_error_gate,
        feasible_only=args.feasible_only,
        constraint_offset=args.constraint_offset,
        tilt_guard=args.tilt_guard,
        tilt_gate=args.tilt_gate,
        guard_samples=args.guard_samples,
        searched_actions=None if args.searched_joints is None else joint_indices(args.searched_joints),
        search_near_limit=args.search_near_limit,
        action_trust_region=args.action_trust_region,
        compute_dtype=args.planner_dtype,
        kernel=args.planner_kernel,
        kernel_rows=args.planner_rows,
        kernel_form=args.planner_kernel_form,
        kernel_block=args.planner_block,
        act=args.act,
        governor_iterations=args.governor_iterations,
        governor_elites=args.governor_elites,
        command_low=(-2.5, -2.5, -1.5),
        command_high=(2.5, 2.5, 1.5),
    )
    pcfg.validate()
    pcfg.check_target(tuple(args.target))
    return pcfg


def run(args) -> None:
    target = tuple(args.target)
    tag = args.tag or (
        "step_down" if args.terrain == "step_down" else "extreme_command" if target == TARGET else "nominal_command"
    )
    pcfg = checked_planner_config(args)  # before anything compiles
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    policy, weights = load_policy(args.run_dir, deployed(args.terrain, args.step_height))
    env = Go1Env(policy.config.env)
    layout = layout_of(policy)
    cons = {
        "joint_limits": joint_position_limits(layout, margin=0.1),
        "roll_pitch": roll_pitch_bounds(
            layout, args.max_roll_pitch, args.max_roll_pitch if args.max_pitch is None else args.max_pitch
        ),
    }
    planner = make_planner(policy, pcfg, [cons[name] for name in args.constraints])
    im = weights["params"]["im"]
    builders = {
        "planner": lambda: planner_controller(planner, im),
        "cloned_policy": lambda: cloned_policy_controller(policy, im),
        "expert": lambda: expert_controller(policy, weights),
    }
    controllers = {name: builders[name]() for name in args.controllers}
    if args.command_ramp > 0:  # the same command filter in front of every controller
        controllers = {n: rate_limited(c, args.command_ramp * env.dt) for n, c in controllers.items()}
    steps = int(round(args.seconds / env.dt))
    result = {"target": target, "robots": args.robots, "seconds": args.seconds, "terrain": args.terrain}
    if args.terrain == "step_down":
        result["step_height"] = args.step_height
    result["device"] = jax.devices()[0].device_kind
    result["planner_config"] = dataclasses.asdict(pcfg)  # "planner" is the planner controller's results
    result["trained_commands"] = trained_commands(args.run_dir, read_config(args.run_dir))
    result["command"] = " ".join(["python", *sys.argv])
    result["command_ramp_per_s"] = args.command_ramp

    def program(ctrl):
        """The closed loop of one controller as a function of (spawn key, perturbation seed): one program
        for every seed (the seed is traced), compiled on the first."""

        def loop(key, pseed):
            c = perturbed(ctrl, args.perturb, pseed) if args.perturb > 0 else ctrl
            return closed_loop(env, c, jnp.asarray(target), key, steps, args.robots, cons)

        return jax.jit(loop)

    programs = {name: program(ctrl) for name, ctrl in controllers.items()}
    for pseed in args.perturb_seed:
        suffix = f"_{pseed}" if len(args.perturb_seed) > 1 else ""  # each seed's outputs: <tag>_<seed>
        result["perturb_std_seed"] = [args.perturb, pseed]
        records = run_seed(args, env, programs, result, pseed, out, f"{tag}{suffix}", suffix)
        plot(records, env.dt, out / f"{tag}{suffix}.png", target)


def run_seed(args, env, programs, result: dict, pseed: int, out: Path, name: str, suffix: str) -> dict:
    """Every controller's closed loop at perturbation seed ``pseed``: writes ``out/<name>.json`` (and the
    records, ``--records`` with ``suffix`` before its extension) and prints the table; returns the
    records to plot."""
    records, saved = {}, {}
    for ctrl, fn in programs.items():
        t0 = time.perf_counter()
        rec = jax.block_until_ready(fn(jax.random.PRNGKey(args.seed), jnp.asarray(pseed, jnp.int32)))
        wall = time.perf_counter() - t0
        if args.records:
            saved.update({f"{ctrl}/{k}": np.asarray(v) for k, v in rec.items() if k != "qpos"})
        records[ctrl] = {k: v for k, v in rec.items() if k not in ("qpos", "dream", "obs", "next_obs")}
        # The first seed's wall time includes the compile; a later seed reuses the program.
        first = pseed == args.perturb_seed[0]
        result[ctrl] = summarize(rec, env.dt) | diagnostics(rec) | {"wall_s": wall, "wall_includes_compile": first}
        if args.terrain == "step_down":
            result[ctrl]["survival"] = float(np.mean(np.asarray(rec["fall"]).sum(0) == 0))
        print(ctrl, json.dumps(result[ctrl]), flush=True)
    (out / f"{name}.json").write_text(json.dumps(result, indent=2))
    if args.records:
        path = Path(args.records)
        np.savez_compressed(path.with_name(f"{path.stem}{suffix}{path.suffix}"), **saved)
    print(
        f"\n{name}\n{'controller':>14} {'vx':>6} {'vy':>6} {'wz':>6} {'max|roll|':>9} {'max|pitch|':>10} "
        f"{'near limit':>10} {'falls':>5} {'feasible':>8} {'pi elites':>9} {'|a-pi|':>7} {'plan used':>9} "
        f"{'departed':>8} {'tilted':>6} {'adv':>7}"
    )
    nan = float("nan")
    for ctrl in programs:
        r = result[ctrl]
        v = r["vx_vy_wz_last_half"]
        print(
            f"{ctrl:>14} {v[0]:>6.2f} {v[1]:>6.2f} {v[2]:>6.2f} {r['max_abs_roll']:>9.3f} "
            f"{r['max_abs_pitch']:>10.3f} {r['steps_within_0.1rad_of_a_limit']:>10.3f} {r['falls']:>5} "
            f"{r.get('n_feasible_mean', nan):>8.1f} {r.get('elite_policy_share_mean', nan):>9.2f} "
            f"{r.get('policy_gap_mean', nan):>7.3f} {r.get('used_plan_mean', nan):>9.2f} "
            f"{r.get('departed_mean', nan):>8.2f} {r.get('tilted_mean', nan):>6.2f} "
            f"{r.get('advantage_mean', nan):>7.3f}"
        )
    print(f"trained on: {json.dumps(result['trained_commands'])}")
    return records


if __name__ == "__main__":
    main()
