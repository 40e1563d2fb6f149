"""The GPU-trained shared checkpoint (../shared/policies) on this CPU: load, evaluate, plan in closed loop."""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
import shlex
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from piploco.checkpoint import load_policy
from piploco.config import PRETRAINED, PRETRAINED_RUN, ConfigError, TrainConfig
from piploco.deploy import Controller, layout_of, make_planner
from piploco.evaluate import EvalConfig, evaluate
from piploco.planner import joint_position_limits

from .conftest import fast_compile_env

SCRIPT = Path(__file__).resolve().parents[1] / "experiments" / "extreme_command.py"
WALK = EvalConfig(run_dir=PRETRAINED, num_envs=1, seconds=5.0, settle_s=1.0, randomization="off")
"""1 robot, flat ground, nominal dynamics, 5 s"""


def import_script(name: str = "extreme_command"):
    """experiments/<name>.py as a module (experiments/ is no package)."""
    sys.path.insert(0, str(SCRIPT.parent))
    try:
        return importlib.import_module(name)
    finally:
        sys.path.remove(str(SCRIPT.parent))


def test_gpu_checkpoint_loads_and_evaluates_on_the_cpu(shared_run):
    policy, weights = load_policy(shared_run)  # saved on a GPU: restored onto this machine's device
    leaves = jax.tree.leaves(weights)
    chex.assert_tree_all_finite(weights)
    assert {x.devices().pop().platform for x in leaves} == {jax.devices()[0].platform}
    assert policy.config.model.variant == "nlm"
    # Its config predates the fields: the barrier bounds, curriculum rule and first-episode start it trained with.
    env = policy.config.env
    assert env.barrier_bounds == "urdf" and env.commands.curriculum_sample == "window" and not env.random_initial_step
    assert env.barrier_relax == math.inf  # trained with the paper's unrelaxed barrier
    assert env.randomization.perturbation == "episode"  # kicks and pushes by each robot's episode steps
    assert env.critic_obs == "clean" and env.terrain.height_sampling == "bilinear"  # as before session 62
    assert weights["params"]["im"]["dyn"]["params"]["Dense_0"]["kernel"].shape[-1] == 512
    out = evaluate(dataclasses.replace(WALK, run_dir=str(shared_run)))["mjx"]
    assert out["fall_rate"] == 0.0 and out["lin_rmse"] < 0.5, out


def test_the_bundled_policy_walks_on_the_cpu():
    """The policy that ships with the package: 1 robot, flat ground, nominal dynamics, 5 s, no fall."""
    assert (PRETRAINED_RUN / "TRAINED.md").is_file()
    policy, weights = load_policy(PRETRAINED)
    chex.assert_tree_all_finite(weights)
    cfg = policy.config  # what TRAINED.md says: the paper preset in the HIMLoco-fidelity env, 750 + 220 iterations
    assert (cfg.ppo.num_envs, cfg.ppo.num_steps, cfg.model.variant, cfg.model.horizon) == (4096, 100, "nlm", 5)
    assert cfg.env.barrier_bounds == "data" and cfg.env.commands.high_vel_share == 0.2
    assert cfg.env.commands.curriculum_sample == "check_step" and cfg.env.random_initial_step
    assert cfg.env.barrier_relax == math.inf  # the paper's unrelaxed barrier
    assert cfg.env.randomization.perturbation == "episode"  # trained before HIMLoco's one clock (session 61)
    assert cfg.env.critic_obs == "clean"  # and before HIMLoco's noisy critic input (session 62)
    assert cfg.env.terrain.height_sampling == "bilinear"  # and its lowest-of-three height reads
    summary = json.loads((PRETRAINED_RUN / "summary.json").read_text())
    assert summary["iterations"] == 220 and summary["final"]["command_vx_max"] > 1.0  # the range widened
    out = evaluate(WALK)["mjx"]
    assert out["fall_rate"] == 0.0 and out["robots"] == 1
    assert out["lin_rmse"] < 0.5, out  # it tracks its commands: it walks, not merely stands
    with pytest.raises(ConfigError, match="bundled pretrained"):  # nothing trains into the package
        TrainConfig(run_dir=PRETRAINED).validate()


def test_sim2sim_on_the_training_terrain_spawns_on_the_tile_and_judges_falls_there():
    """--sim2sim-terrain train: the C model carries the run's heightfield; an episode spawns on a tile of the
    row asked (a random column) at the terrain's height by the env's rule and reports that row; a fall is
    judged over the terrain (the trunk 5 cm above the ground has fallen, standing has not); the bundled
    policy walks 2 s on it. A row past the map stops in one line."""
    from piploco.evaluate import Sim2Sim
    from piploco.go1 import constants as C

    policy, weights = load_policy(PRETRAINED)
    terrain = policy.config.env.terrain
    assert terrain.kind == "mixed"
    sim = Sim2Sim(policy, weights, terrain=terrain, level=2)
    assert sim.model.nhfield == 1 and sim.model.opt.iterations == 100  # the heightfield, the full solve
    row = sim._place(jax.random.PRNGKey(3))
    q = sim.data.qpos.copy()
    tiles = np.asarray(sim.env.terrain.origins[2])[:, :2]
    assert row == 2.0 and np.min(np.max(np.abs(tiles - q[:2]), axis=-1)) <= sim.cfg.reset_xy + 1e-5
    ground = float(sim.ground(jnp.asarray(q[:2], jnp.float32)))
    assert abs(ground) > 1e-3  # not the flat origin: the tile's own surface
    assert q[2] == pytest.approx(ground + C.START_HEIGHT, abs=1e-5)
    assert not bool(sim.fallen(jnp.asarray(q, jnp.float32)))
    low = q.copy()
    low[2] = ground + 0.05
    assert bool(sim.fallen(jnp.asarray(low, jnp.float32)))
    ep = sim.episode(jax.random.PRNGKey(0), steps=100, settle_steps=25)
    assert ep["level"] == 2.0 and ep["falls"] == 0 and ep["count"] == 75, ep
    with pytest.raises(ConfigError, match="past the terrain's 10 rows"):
        Sim2Sim(policy, weights, terrain=terrain, level=10)
    for bad, match in (({"sim2sim_terrain": "rough"}, "sim2sim_terrain"), ({"sim2sim_level": -2}, "sim2sim_level")):
        with pytest.raises(ConfigError, match=match):
            EvalConfig(run_dir=".", **bad).validate()


def test_extreme_command_script_runs_the_planner_on_one_robot(shared_run, tmp_path):
    small = ["--samples", "16", "--policy-samples", "4", "--elites", "4", "--iterations", "1", "--horizon", "2"]
    cmd = [sys.executable, str(SCRIPT), str(shared_run), "--robots", "1", *small]
    target = [1.0, 0.5, 0.2]
    args = ["--target", *map(str, target), "--seconds", "0.08", "--controllers", "planner", "--out", str(tmp_path)]
    npz = tmp_path / "records.npz"
    res = subprocess.run(
        [*cmd, *args, "--records", str(npz)], capture_output=True, text=True, timeout=900, env=fast_compile_env()
    )
    assert res.returncode == 0, res.stderr[-2000:]
    rec = dict(np.load(npz))
    T, obs = 4, 45
    assert rec["planner/dream"].shape == (T, 1, 3, obs) and rec["planner/action"].shape == (T, 1, 12)
    assert rec["planner/constraint/joint_limits"].shape == (T, 1) and np.all(np.isfinite(rec["planner/command"]))
    assert rec["planner/plan/n_feasible"].shape == (T, 1)
    # The env holds the target; each dream starts from the real observation with the chosen command.
    np.testing.assert_allclose(
        rec["planner/obs"][1:, :, :3], np.broadcast_to(np.multiply(target, [2, 2, 0.25]), (3, 1, 3)), rtol=1e-6
    )
    np.testing.assert_allclose(rec["planner/dream"][:, :, 0, 3:], rec["planner/obs"][:, :, 3:], rtol=1e-6)
    np.testing.assert_allclose(rec["planner/dream"][:, :, 0, :3], rec["planner/command"] * [2, 2, 0.25], rtol=1e-6)
    out = json.loads((tmp_path / "nominal_command.json").read_text())
    p = out["planner"]
    assert p["falls"] == 0 and 0 <= p["used_plan_mean"] <= 1 and p["n_feasible_mean"] >= 0
    assert {"elite_policy_share_mean", "policy_gap_mean", "advantage_mean"} <= set(p)
    assert out["trained_commands"]["vx_range"] == [-1.0, 1.0]
    assert out["planner_config"]["num_samples"] > 0 and "tilt_guard" in out["planner_config"]
    assert "plan used" in res.stdout and "trained on" in res.stdout


def test_command_response_script_dreams_and_runs_the_policy_under_scaled_commands(shared_run, tmp_path):
    """experiments/command_response.py on one robot: the world runs at each scaled command, and the
    dream's figures have their hand-worked values where the command is the target."""
    from piploco.deploy import tracking_scales

    cr = import_script("command_response")
    argv = [str(shared_run), "--robots", "1", "--seconds", "0.6", "--horizon", "4", "--command-ramp", "0"]
    argv += ["--target", "1", "0.5", "0.2", "--scales", "1", "0.9", "--out", str(tmp_path)]
    out = cr.run(cr.parser().parse_args(argv))
    assert json.loads((tmp_path / "command_response.json").read_text()) == json.loads(json.dumps(out))
    one, low = out["scales"]
    np.testing.assert_allclose(low["command"], [0.9, 0.45, 0.2], rtol=1e-6)
    # The env holds each scaled command, so the policy saw it at every step.
    np.testing.assert_allclose(low["world"]["command_mean"], low["command"], rtol=1e-6)
    assert out["window_states"] == 3 and one["world"]["falls"] == 0  # starts 15, 20, 25 of 30 steps, one robot
    # Under the target itself, scoring with nu or with the target is one number, and the governor is its
    # maximum: the weight times the infinite tail of both tracking rewards at 1.
    assert one["dream"]["return_nu"] == one["dream"]["return_target"]
    w_lin, w_ang = tracking_scales(load_policy(shared_run)[0])
    np.testing.assert_allclose(one["dream"]["governor"], (w_lin + w_ang) / (1 - 0.99), rtol=1e-5)
    assert low["dream"]["governor"] < one["dream"]["governor"]
    for k in ("roll", "pitch"):
        assert 0 <= one["dream"][k] < 1 and 0 <= one["world"][f"window_peak_{k}"] < 1


def test_experiment_script_reports_bad_input_in_one_line(shared_run, tmp_path, monkeypatch, capsys):
    """The script's own main (in this process: a subprocess per case only adds imports): exit status 2
    and one "error:" line for each bad input, raised before anything compiles."""
    extreme_command, command_response = import_script(), import_script("command_response")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "config.json").write_text((shared_run / "config.json").read_text())  # no checkpoints
    for script, args in (
        (extreme_command, [str(broken)]),
        (extreme_command, [str(shared_run), "--target", "2.5", "0", "0"]),
        (extreme_command, [str(tmp_path / "missing")]),
        (extreme_command, [str(shared_run), "--command-ramp", "-1"]),
        (extreme_command, [str(shared_run), "--perturb", "nan"]),
        (extreme_command, [str(shared_run), "--governor-iterations", "2", "--governor-elites", "31"]),
        (command_response, [str(shared_run), "--scales", "0.9", "1"]),
        (command_response, [str(shared_run), "--seconds", "0.1"]),
    ):
        monkeypatch.setattr(sys, "argv", [script.__file__, *args])
        with pytest.raises(SystemExit) as exit_:
            script.main()
        err = capsys.readouterr().err
        lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
        assert exit_.value.code == 2 and len(lines) == 1 and "Traceback" not in err, err[-1500:]


def stubbed_gpu_script(tmp_path, script: str, env: dict, *args: str):
    """experiments/<script> run on a packed stub run with python3 and nvidia-smi stubbed (each python3
    call logged, nothing run): (the finished process, every extreme_command.py call's arguments)."""
    bin_ = tmp_path / "bin"
    bin_.mkdir(exist_ok=True)
    log = tmp_path / "calls.txt"
    log.write_text("")
    # One write per call (O_APPEND): runs side by side (gpu_train.sh's RUNS) must not interleave their lines.
    (bin_ / "python3").write_text(f'#!/usr/bin/env bash\nline=$(printf "%q " "$@")\necho "$line" >> {log}\n')
    (bin_ / "nvidia-smi").write_text("#!/usr/bin/env bash\necho stub\n")
    for f in bin_.iterdir():
        f.chmod(0o755)
    run_dir = tmp_path / "pack" / "nlm"
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text("{}")
    subprocess.run(["tar", "czf", str(tmp_path / "run.tgz"), "-C", str(tmp_path / "pack"), "nlm"], check=True)
    work = tmp_path / "work"
    work.mkdir(exist_ok=True)
    if not (work / "experiments").exists():
        (work / "experiments").symlink_to(SCRIPT.parent)
    tag = f"test_{tmp_path.name}"
    env = {"PATH": f"{bin_}:/usr/bin:/bin", "OUT": str(tmp_path / "out"), "PTAG": tag, **env}
    try:
        cmd = ["bash", f"experiments/{script}", *(args or [str(tmp_path / "run.tgz")])]
        done = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True)
    finally:
        shutil.rmtree(f"/tmp/stage_{tag}", ignore_errors=True)  # gpu_common.sh's staging folder
    calls = [shlex.split(ln)[1:] for ln in log.read_text().splitlines() if "extreme_command.py" in ln]
    return done, calls


def checked_tags(calls) -> list[str]:
    """Each extreme_command.py call parsed and checked as the script checks it (a typo in a GPU script
    costs a device call); the output paths it would write, which must all differ."""
    extreme_command = import_script()
    tags = []
    for argv in calls:
        args = extreme_command.parser().parse_args(argv)
        extreme_command.checked_planner_config(args)
        tags += [str(Path(args.out) / f"{args.tag}_{p}") for p in args.perturb_seed]
    assert len(set(tags)) == len(tags)
    return tags


def test_gpu_planner_script_asks_only_for_runs_the_experiment_script_accepts(tmp_path):
    """experiments/gpu_planner.sh with every stage on (all variants, seed 1): every extreme_command.py call
    it would make on the GPU parses, passes the script's own checks, and writes under a name of its own."""
    done, calls = stubbed_gpu_script(tmp_path, "gpu_planner.sh", {"VSEED": "1"})
    assert done.returncode == 0, done.stderr[-1500:]
    assert len(calls) == 3 + 37  # three experiments, every variant
    checked_tags(calls)
    assert all(a[a.index("--seed") + 1] == "1" for a in calls[3:])


def test_gpu_spread_script_runs_every_controller_and_experiment_on_all_seeds(tmp_path):
    """experiments/gpu_spread.sh with two experiments and two planner settings: one call per experiment
    and controller (the policy and each setting), each over perturbation seeds 0..SEEDS-1, all accepted by
    extreme_command.py and written under names of their own; bad settings stop it with one line."""
    variants = "A=--governor-iterations 6 --command-weight 0.25;gate-0.3=--tilt-gate 0.3"
    env = {"SPREAD_EXP": "step_down extreme", "SPREAD_VARIANTS": variants, "SEEDS": "3"}
    done, calls = stubbed_gpu_script(tmp_path, "gpu_spread.sh", env)
    assert done.returncode == 0, done.stderr[-1500:]
    assert len(calls) == 2 * 3
    tags = checked_tags(calls)
    assert all(a[a.index("--perturb-seed") + 1 : a.index("--perturb-seed") + 4] == ["0", "1", "2"] for a in calls)
    names = {Path(t).name for t in tags}
    assert {"run_spread_step_down_planner_gate-0.3_seed0_2", "run_spread_policy_seed0_0"} <= names
    assert "no run finished" in done.stdout  # the stub wrote no results: said per controller, no traceback
    for bad in ({"SPREAD_EXP": "stairs"}, {"SPREAD_VARIANTS": "A --tilt-gate 1"}, {"SEEDS": "0"}):
        done, calls = stubbed_gpu_script(tmp_path, "gpu_spread.sh", bad)
        assert done.returncode == 2 and len(done.stdout.strip().splitlines()) == 1 and not calls, done.stdout


def test_gpu_scripts_pack_only_the_files_of_their_own_run(tmp_path):
    """gpu_common.sh empties its stage folder first: a file an earlier lease left in /tmp/stage_TAG on the
    same machine (session 67 found session 66's packed beside its own) does not come back as this run's."""
    stage = Path(f"/tmp/stage_test_{tmp_path.name}")
    stage.mkdir(parents=True, exist_ok=True)
    (stage / "bench_stale.json").write_text("{}")
    done, _ = stubbed_gpu_script(tmp_path, "gpu_spread.sh", {"SPREAD_EXP": "step_down", "SEEDS": "1"})
    assert done.returncode == 0, done.stderr[-1500:]
    with tarfile.open(tmp_path / "out" / f"results_test_{tmp_path.name}.tgz") as tar:
        names = tar.getnames()
    assert "./gpu.txt" in names and not any("stale" in n for n in names), names


def test_gpu_train_script_resumes_a_run_left_on_a_warm_machine(tmp_path):
    """experiments/gpu_train.sh with RESUME=1: a variant whose runs/VARIANT holds a checkpoint (left by the
    previous call on a machine still warm) trains on with --resume; one without starts afresh and says so;
    without RESUME the script never resumes."""

    def train_calls(env, checkpoint: bool):
        ckpt = tmp_path / "work" / "runs" / "nlm" / "checkpoints" / "250"
        shutil.rmtree(tmp_path / "work" / "runs", ignore_errors=True)
        if checkpoint:
            ckpt.mkdir(parents=True)
        done, _ = stubbed_gpu_script(tmp_path, "gpu_train.sh", {"XC": "0", **env}, "nlm", "--time-limit-s", "450")
        calls = [shlex.split(ln) for ln in (tmp_path / "calls.txt").read_text().splitlines() if "piploco.train" in ln]
        assert len(calls) == 1, done.stdout + done.stderr
        return done, calls[0]

    done, argv = train_calls({"RESUME": "1"}, checkpoint=True)
    assert (
        "--resume" in argv
        and argv[-2:] == ["--time-limit-s", "450"]
        and "resuming runs/nlm at iteration 250" in done.stdout
    )
    done, argv = train_calls({"RESUME": "1"}, checkpoint=False)
    assert "--resume" not in argv and "starting at iteration 0" in done.stdout
    _, argv = train_calls({}, checkpoint=True)
    assert "--resume" not in argv


def test_gpu_bench_train_takes_the_rollout_length_from_train_args(tmp_path):
    """gpu_bench.sh train: brax's 24-step rollout by default; a --steps in TRAIN_ARGS replaces it, so the
    command bench_train.py records holds one --steps."""
    for env, steps in (({}, ["24"]), ({"TRAIN_ARGS": "--steps 100 --iterations 4 --variants nlm"}, ["100"])):
        done, _ = stubbed_gpu_script(tmp_path, "gpu_bench.sh", env, "train")
        line = [ln for ln in (tmp_path / "calls.txt").read_text().splitlines() if "bench_train.py" in ln]
        assert done.returncode == 0 and len(line) == 1, done.stdout + done.stderr
        argv = shlex.split(line[0])
        assert [argv[i + 1] for i, a in enumerate(argv) if a == "--steps"] == steps, argv


def test_gpu_bench_flags_runs_one_planner_process_per_flag_set(tmp_path):
    """gpu_bench.sh flags: one bench_planner.py process per PLANNER_FLAGS set, each its own JSON."""
    env = {"PLANNER_FLAGS": "base=;two=--xla_a=1 --xla_b=2"}
    done, _ = stubbed_gpu_script(tmp_path, "gpu_bench.sh", env, "flags")
    lines = [shlex.split(ln) for ln in (tmp_path / "calls.txt").read_text().splitlines() if "bench_planner.py" in ln]
    assert done.returncode == 0 and len(lines) == 2, done.stdout + done.stderr
    assert [Path(a[a.index("--out") + 1]).name for a in lines] == [
        f"bench_planner_flags_{n}.json" for n in ("base", "two")
    ]
    assert "== two: XLA_FLAGS='--xla_a=1 --xla_b=2'" in done.stdout


def test_gpu_train_script_runs_named_runs_side_by_side(tmp_path):
    """RUNS="NAME=VARIANT [FLAGS];...": one piploco.train per run, each in runs/NAME with its own flags
    before the shared overrides, every call accepted by piploco.train's parser; bad entries stop in one line."""
    from piploco.train import parse_args

    runs = "nlm=nlm;nlm_s5=nlm --model.dynamics-stride 5;trunk=himloco --env.termination trunk --env.barrier-relax 5"
    env = {"XC": "0", "RUNS": runs, "EVAL": "1", "EVAL_FLAGS": "--solver-iterations 4"}
    done, _ = stubbed_gpu_script(tmp_path, "gpu_train.sh", env, "-", "--time-limit-s", "450")
    lines = (tmp_path / "calls.txt").read_text().splitlines()
    calls = [shlex.split(ln)[2:] for ln in lines if "piploco.train" in ln]  # without "-m piploco.train"
    assert done.returncode == 0 and len(calls) == 3, done.stdout + done.stderr
    evals = [shlex.split(ln) for ln in lines if "piploco.evaluate" in ln]  # EVAL_FLAGS reach each evaluation
    assert len(evals) == 3 and all(e[e.index("--solver-iterations") + 1] == "4" for e in evals), lines
    cfgs = sorted((parse_args(a) for a in calls), key=lambda c: c.run_dir)  # launched side by side: any order
    assert [c.run_dir for c in cfgs] == ["runs/nlm", "runs/nlm_s5", "runs/trunk"]
    assert [c.model.dynamics_stride for c in cfgs] == [1, 5, 1] and cfgs[2].model.variant == "himloco"
    assert cfgs[2].env.termination == "trunk" and cfgs[2].env.barrier_relax == 5
    assert all(c.time_limit_s == 450 for c in cfgs)
    for bad in ("nlm", "a=nlm;a=himloco", "b c=nlm"):
        done, _ = stubbed_gpu_script(tmp_path, "gpu_train.sh", {"RUNS": bad}, "-")
        assert done.returncode == 2 and len(done.stdout.strip().splitlines()) == 1, done.stdout


def test_perturbed_controller_adds_seeded_noise_and_keeps_the_inner_keys():
    """extreme_command.perturbed: eps * N(0, 1) on every action, the same for one seed and different for
    another, while the wrapped controller sees exactly the keys it would see alone."""
    extreme_command = import_script()
    seen = []

    def act(carry, obs, target, key):
        seen.append(key)
        return jnp.ones((4000, 12)), target, carry, {}

    inner = Controller(lambda n: jnp.zeros(()), act)
    key, target = jax.random.PRNGKey(7), jnp.zeros((4000, 3))
    a0 = extreme_command.perturbed(inner, 0.01, 0).act(jnp.zeros(()), {}, target, key)[0]
    a0_again = extreme_command.perturbed(inner, 0.01, 0).act(jnp.zeros(()), {}, target, key)[0]
    a1 = extreme_command.perturbed(inner, 0.01, 1).act(jnp.zeros(()), {}, target, key)[0]
    assert all(jnp.array_equal(k, key) for k in seen)
    np.testing.assert_array_equal(a0, a0_again)
    assert abs(float(jnp.std(a0 - 1)) - 0.01) < 0.0005 and abs(float(jnp.mean(a0 - 1))) < 0.0005
    assert float(jnp.max(jnp.abs(a1 - a0))) > 0.01


def test_noise_floor_spread_matches_hand_values(tmp_path, capsys, monkeypatch):
    """experiments/noise_floor.py: min / median / max / sample std of each figure over runs."""
    noise_floor = import_script("noise_floor")
    runs = []
    for roll in (0.28, 0.29, 0.31):
        row = {name: 0.0 for name in noise_floor.FIGURES} | {"max_abs_roll": roll, "vx_vy_wz_last_half": [roll, 1, 0]}
        runs.append({"cloned_policy": row, "command": f"run {roll}"})
    s = noise_floor.spread(runs, "cloned_policy")["max_abs_roll"]
    assert s["min"] == 0.28 and s["median"] == 0.29 and s["max"] == 0.31
    assert abs(s["std"] - np.std([0.28, 0.29, 0.31], ddof=1)) < 1e-12
    assert "survival" not in noise_floor.spread(runs, "cloned_policy")  # only where every run has it
    for r, share in zip(runs, (0.75, 1.0, 0.5)):
        r["cloned_policy"]["survival"] = share
    assert noise_floor.spread(runs, "cloned_policy")["survival"]["median"] == 0.75
    with pytest.raises(ValueError, match="no 'planner'"):
        noise_floor.spread(runs, "planner")
    paths = []
    for i, r in enumerate(runs):
        paths.append(tmp_path / f"{i}.json")
        paths[-1].write_text(json.dumps(r))
    out = tmp_path / "spread.json"
    monkeypatch.setattr(sys, "argv", ["noise_floor.py", *map(str, paths), "--json", str(out)])
    noise_floor.main()
    assert json.loads(out.read_text())["runs"] == ["run 0.28", "run 0.29", "run 0.31"]
    assert "3 runs of cloned_policy" in capsys.readouterr().out
    for bad in ([str(paths[0])], [*map(str, paths[:2]), "--controller", "planner"]):  # one run; no such controller
        monkeypatch.setattr(sys, "argv", ["noise_floor.py", *bad])
        with pytest.raises(SystemExit) as exit_:
            noise_floor.main()
        assert exit_.value.code == 2 and capsys.readouterr().err.startswith("error:")


def test_bfloat16_planner_moves_the_first_action_less_than_resampling_does(shared_run):
    """compute_dtype='bfloat16' on the shared checkpoint: the networks compute in bfloat16, the plan
    comes back in float32, and with the same key its first action is closer to the float32 plan's
    than the float32 planner's own first actions under two keys are to each other (the tolerance:
    the sampling noise; experiments/planner_tolerance.py, which checks the fused kernel the same way on
    a GPU). Observations: the cloned policy dreamed from standing under (2, 2, 0.5)."""
    tol = import_script("planner_tolerance")
    policy, weights = load_policy(shared_run)
    params = weights["params"]["im"]
    obs = tol.dreamed_observations(policy, params)
    cfg = tol.base_config()
    cons = (joint_position_limits(layout_of(policy)),)
    bf16_cfg = dataclasses.replace(cfg, compute_dtype="bfloat16")
    # The fleet's planner runs the two heads one after the other (the plans are the same: test_planner.py).
    assert make_planner(policy, cfg, cons).fns.prepare is not None
    assert make_planner(policy, cfg, cons, stacked_heads=False).fns.prepare is None
    bf16 = make_planner(policy, bf16_cfg, cons)
    target = jnp.asarray(tol.TARGET)
    assert "bf16" in str(jax.make_jaxpr(bf16.plan)(params, bf16.init_state(), obs[0], target, jax.random.PRNGKey(0)))

    a32, a32_other = tol.first_actions(policy, params, obs, cfg, (0, 1))
    (a16,) = tol.first_actions(policy, params, obs, bf16_cfg, (0,))
    assert a16.dtype == jnp.float32
    chex.assert_tree_all_finite(a16)
    # Measured on a 2-core AMD EPYC (jax 0.10.2): bfloat16 vs float32 0.10, key 0 vs key 1 0.16.
    assert tol.rms(a16, a32) < tol.rms(a32_other, a32), (tol.rms(a16, a32), tol.rms(a32_other, a32))
    # The script's one-line refusals of a bad setting, before anything loads.
    assert tol.main([str(shared_run), "--setting", "x=float16/xla"]) == 2
    assert tol.main([str(shared_run), "--setting", "x=bfloat16/pallas/24"]) == 2
    assert tol.main([str(shared_run.parent / "no_such_run")]) == 2


def test_records_summary_matches_hand_values(tmp_path, capsys, monkeypatch):
    """experiments/records_summary.py: window and robot peaks, command steps and fallback reasons."""
    rs = import_script("records_summary")
    roll = np.zeros((5, 2))
    roll[1, 0], roll[3, 1] = -0.3, 0.2  # robot 0 peaks at step 1, robot 1 at step 3
    command = np.zeros((5, 2, 3))
    command[2:, 0, 0] = 0.5  # one step of 0.5 on robot 0; the other 7 steps do not move
    used = np.array([[1, 1], [0, 1], [0, 0], [1, 0], [0, 1]], bool)  # 5 fallbacks; flips: 3 of 4 and 2 of 4
    model_error = np.where(np.arange(5)[:, None] == 1, 0.01, 0.001) * np.ones((5, 2))  # gate fails at step 1
    advantage = np.where(np.arange(5)[:, None] == 2, -1.0, 1.0) * np.ones((5, 2))  # no gain at step 2
    rec = {
        "roll": roll,
        "command": command,
        "plan/used_plan": used,
        "plan/model_error": model_error,
        "plan/advantage": advantage,
    }
    s = rs.summarize(rec, 0.5, model_error_gate=0.004, windows=((0.0, 1.0), (1.0, 3.0)))
    assert s["windows"] == {
        "0-1 s": {"max_abs_roll": 0.3, "at_s": 0.5, "robot": 0},
        "1-3 s": {"max_abs_roll": 0.2, "at_s": 1.5, "robot": 1},
    }
    assert s["robots"] == [{"peak_abs_roll": 0.3, "at_s": 0.5}, {"peak_abs_roll": 0.2, "at_s": 1.5}]
    assert s["command_jump_p50_p90_p99_max"][0] == 0.0 and s["command_jump_p50_p90_p99_max"][3] == 0.5
    assert s["plan_used"] == 0.5 and s["decision_flips_per_step"] == 0.625
    # fallbacks: (1, 0) gate; (2, 0) and (2, 1) no advantage; (3, 1) and (4, 0) another test
    assert s["fallback_because"] == {"model_error_gate": 0.2, "no_advantage": 0.4, "other_test": 0.4}
    assert "fallback_because" not in rs.summarize({"roll": roll, "command": command}, 0.5)  # the policy's records
    path = tmp_path / "r.npz"
    np.savez(path, **{f"planner/{k}": v for k, v in rec.items()})
    monkeypatch.setattr(
        sys, "argv", ["records_summary.py", str(path), "--dt", "0.5", "--json", str(tmp_path / "s.json")]
    )
    rs.main()
    assert "plan applied 0.500" in capsys.readouterr().out
    assert json.loads((tmp_path / "s.json").read_text())["plan_used"] == 0.5
    # --result: the run's gate, and its step from its seconds over the records' 5 steps
    (tmp_path / "r.json").write_text(json.dumps({"seconds": 2.5, "planner_config": {"model_error_gate": 0.004}}))
    monkeypatch.setattr(
        sys,
        "argv",
        ["records_summary.py", str(path), "--result", str(tmp_path / "r.json"), "--json", str(tmp_path / "s.json")],
    )
    rs.main()
    assert json.loads((tmp_path / "s.json").read_text())["fallback_because"] == s["fallback_because"]
    windows = json.loads((tmp_path / "s.json").read_text())["windows"]
    assert list(windows) == ["0-0.8 s", "0.8-1.6 s", "1.6-5 s"]  # steps at 0, 0.5, ..., 2 s: none in 5-10 s
    # --trace: per robot and 1-s window (two steps each), the largest error, pitch and roll, and the falls
    rec |= {"pitch": -2 * roll, "fall": np.zeros((5, 2), bool)}
    rec["fall"][3, 1] = True
    tr = rs.trace(rec, 0.5, 1.0)
    assert tr["window_start_s"] == [0.0, 1.0, 2.0] and tr["falls_s"] == [[], [1.5]]
    assert tr["abs_pitch"][0] == [0.6, 0.0, 0.0] and tr["abs_roll"][1] == [0.0, 0.2, 0.0]
    assert tr["model_error"][0] == [0.01, 0.001, 0.001]
    assert "model_error" not in rs.trace({k: rec[k] for k in ("roll", "pitch", "fall")}, 0.5, 1.0)
    assert windows["0-0.8 s"] == {"max_abs_roll": 0.3, "at_s": 0.5, "robot": 0}  # step 1 at 0.5 s, not 0.02 s
    monkeypatch.setattr(sys, "argv", ["records_summary.py", str(path), "--controller", "cloned_policy"])
    with pytest.raises(SystemExit) as exit_:
        rs.main()
    assert exit_.value.code == 2 and "no 'cloned_policy' records" in capsys.readouterr().err


def test_command_curriculum_check_pass_chance_matches_hand_values():
    """experiments/command_curriculum_check.py's Monte Carlo of HIMLoco's check against closed forms."""
    check = import_script("command_curriculum_check").check_step_pass
    rng = np.random.default_rng(0)
    # Every episode scores 0.9: the check passes whenever one ends on its step, 1 - e^-lambda.
    assert abs(check(np.full(50, 0.9), 0.8, 20000, rng) - (1 - np.exp(-0.8))) < 0.015
    assert check(np.full(50, 0.5), 5.0, 2000, rng) == 0.0 and check(np.array([]), 5.0, 100, rng) == 0.0
    # Half score 1.0, half 0.55: k episodes pass when j of them score 1.0 with 0.55 + 0.45 j / k > 0.8, 9 j > 5 k.
    mixed, lam = np.array([1.0, 0.55] * 25), 1.0
    exact = sum(
        np.exp(-lam) * lam**k / math.factorial(k) * sum(math.comb(k, j) for j in range(k + 1) if 9 * j > 5 * k) / 2**k
        for k in range(1, 15)
    )
    assert abs(check(mixed, lam, 40000, rng) - exact) < 0.01


def test_training_terrain_env_takes_another_termination_rule():
    """run_env.policy_on_training_terrain (command_curriculum_check.py / termination_check.py): the run's
    rule by default, ``termination`` replaces it, and a bad rule stops in one line naming the script."""
    rollout_env = import_script("run_env").policy_on_training_terrain
    policy, _, env = rollout_env("x.py", "pretrained", 9, auto_reset=True)
    assert env.config.termination == policy.config.env.termination == "height_tilt"
    assert not env.config.commands.curriculum and env.config.auto_reset
    assert rollout_env("x.py", "pretrained", 9, auto_reset=True, termination="trunk")[2].config.termination == "trunk"
    with pytest.raises(SystemExit, match="x.py: env.termination must be"):
        rollout_env("x.py", "pretrained", 9, auto_reset=True, termination="contact")
