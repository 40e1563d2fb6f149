"""Go1 training end to end on the CPU: learning, checkpoints, bit-exact resume, faults, evaluation.

Every run here shares one config, so `piploco.train.programs` compiles its programs once.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import threading
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from piploco.checkpoint import CheckpointError, load_policy
from piploco.config import ConfigError, TrainConfig
from piploco.env import Go1Env
from piploco.evaluate import EvalConfig, evaluate
from piploco.train import Run, main, programs

from .conftest import fast_jit, tiny_train_config

ITERS = 60
SEEDS = 4  # the learning test averages vmapped seeds: one seed's gain spans the frozen policy's
# The gain of the per-step reward, mean of iterations 51-60 minus mean of 1-10, averaged over SEEDS
# seeds must exceed this. `python experiments/learning_test_spread.py --seeds 12 --group 4 --iterations 60`
# measured, over 12 seeds on a 2-core AMD EPYC at the suite's compile level (tests/conftest.py,
# TRAIN_COMPILE; experiments/results/learning_test_spread_s64/), single-seed gains of 0.0031..0.0139
# learning and -0.0025..0.0026 with the learning rate frozen at 0; averaged over 4 seeds (every choice
# of 4 of the 12), 0.0063..0.0104 learning and -0.0011..0.0019 frozen (at XLA's default level, session
# 62: 0.0073..0.0117 and -0.0011..0.0019). A different CPU's floating point moves the trajectory as a
# different seed does. The threshold sits mid-gap. (At 40 iterations the same measurement overlapped:
# 4-seed means 0.0023..0.0068 learning against 0.0003..0.0033 frozen, and 0.0019..0.0096 learning with
# the clean critic input: too short a run to tell learning from the frozen policy's drift on any CPU.)
MIN_GAIN = 0.0040


def tiny(run_dir, **kw):
    return tiny_train_config(run_dir, **{"num_iterations": ITERS, "num_seeds": SEEDS} | kw)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("run") / "a"
    summary = Run(tiny(run_dir))()
    return run_dir, summary


def _final_state(run_dir, cfg):
    run = Run(dataclasses.replace(cfg, resume=True))
    return run.initial_state()


def test_tiny_go1_run_improves_without_recompiling(trained):
    run_dir, summary = trained
    history = json.loads((run_dir / "history.json").read_text())
    assert [h["iteration"] for h in history] == [10, 20, 30, 40, 50, 60]
    # Chunk means over 10 iterations, averaged over the seeds (see MIN_GAIN for the measured spread).
    first, last = history[0]["reward/total"], history[-1]["reward/total"]
    assert last - first > MIN_GAIN, (first, last, history[0]["per_seed"]["reward/total"])
    assert len(history[-1]["per_seed"]["reward/total"]) == SEEDS
    assert history[-1]["train/action_std"] < history[0]["train/action_std"]
    _, _, chunk, _ = programs(tiny(run_dir))
    assert chunk._cache_size() == 1  # one program for all four chunks
    assert summary["iterations"] == ITERS and (run_dir / "summary.json").is_file()


def test_kill_and_resume_reproduces_the_uninterrupted_run_exactly(trained, tmp_path):
    import shutil

    run_a, _ = trained
    run_b = tmp_path / "b"
    # A run "killed" after its checkpoint at 50: run_a's directory as it stood then...
    (run_b / "checkpoints").mkdir(parents=True)
    shutil.copy(run_a / "config.json", run_b / "config.json")
    shutil.copytree(run_a / "checkpoints" / "50", run_b / "checkpoints" / "50")
    ha = json.loads((run_a / "history.json").read_text())
    logged = ha[:5]
    stale = dict(logged[-1], iteration=60)  # ...having logged iteration 60, whose checkpoint never came
    (run_b / "history.json").write_text(json.dumps(logged + [stale]))
    Run(tiny(run_b, resume=True))()
    _, _, chunk, _ = programs(tiny(run_b))
    assert chunk._cache_size() == 1  # a restored state runs the fresh run's program, no recompile
    a = _final_state(run_a, tiny(run_a))
    b = _final_state(run_b, tiny(run_b))
    chex.assert_trees_all_equal(a, b)  # same tree, every leaf bit for bit
    hb = json.loads((run_b / "history.json").read_text())
    assert [h["iteration"] for h in hb] == [10, 20, 30, 40, 50, 60]  # the curve before the kill is kept
    assert hb[:5] == logged  # 60 recomputed, as the uninterrupted run logged it:
    assert ha[-1]["reward/total"] == hb[-1]["reward/total"] and ha[-1]["train/kl"] == hb[-1]["train/kl"]


def test_a_new_run_starts_from_another_runs_weights(trained, tmp_path):
    """init_from: the new run's first weights are the source's latest policy item, seed by seed, while its
    optimizers and iteration start afresh; it trains on the same compiled chunk, starting where the source
    ended (its action std). Another seed count or other layers stop it in one line before any compile."""
    run_a, _ = trained
    cfg = tiny(tmp_path / "b", init_from=str(run_a), num_iterations=10)
    ts = Run(cfg).initial_state()
    for i in (0, 2):
        src = load_policy(run_a, seed_index=i)[1]
        mine = jax.tree.map(lambda x, i=i: x[i], {"params": ts.params, "norm_state": ts.norm_state})
        chex.assert_trees_all_equal(mine, {k: src[k] for k in mine})
    fresh = Run(tiny(tmp_path / "c")).initial_state()
    chex.assert_trees_all_equal(
        (ts.opt_ac, ts.opt_im, ts.lr, ts.iteration), (fresh.opt_ac, fresh.opt_im, fresh.lr, fresh.iteration)
    )
    assert json.loads((tmp_path / "b" / "config.json").read_text())["init_from"] == str(run_a)
    shutil.rmtree(tmp_path / "b")
    Run(cfg)()
    _, _, chunk, _ = programs(cfg)
    assert chunk._cache_size() == 1  # the source's weights reach the chunk as a fresh run's do
    std = lambda d: json.loads((d / "history.json").read_text())  # noqa: E731
    a, b = std(run_a), std(tmp_path / "b")
    a_first, a_last, b_first = (h["train/action_std"] for h in (a[0], a[-1], b[0]))
    assert abs(b_first - a_last) < abs(b_first - a_first), (a_first, a_last, b_first)
    with pytest.raises(CheckpointError, match="trained 4 seeds: start 1 or 4 from it, not 3"):
        Run(tiny(tmp_path / "d", init_from=str(run_a), num_seeds=3))
    wider = dataclasses.replace(cfg.model, hidden=(64, 32))
    with pytest.raises(
        CheckpointError, match=r"networks differ from this run's \(.*Dense_1.* is \(64,\) there, \(32,\) here"
    ):
        Run(dataclasses.replace(cfg, run_dir=str(tmp_path / "e"), model=wider))
    with pytest.raises(CheckpointError, match="not a piploco run directory"):
        Run(tiny(tmp_path / "f", init_from=str(tmp_path / "nothing")))
    assert not (tmp_path / "e").exists() and not (tmp_path / "f" / "config.json").exists()


def test_a_run_directory_in_use_is_refused(trained):
    from piploco.train import RunLock

    run_dir, _ = trained
    holder = RunLock(run_dir).acquire()  # another trainer holds the directory
    try:
        with pytest.raises(CheckpointError, match=r"in use by pid \d+ on host"):
            Run(tiny(run_dir, resume=True))
    finally:
        holder.release()
    # A lock file left by a process that died is not held: the directory is usable again.
    assert (run_dir / ".lock").is_file()
    RunLock(run_dir).acquire().release()


def test_policy_loader_and_checkpoint_errors(trained, tmp_path):
    run_dir, _ = trained
    policy, weights = load_policy(run_dir)  # the acting networks only: no trainer, env or optimizer
    act = policy.make_act(**weights)
    shapes = Go1Env(policy.config.env).observation_size  # building the env compiles nothing
    obs = {name: jnp.zeros((2, *shape)) for name, shape in shapes.items()}
    assert act(obs, jax.random.PRNGKey(0)).shape == (2, 12)

    with pytest.raises(CheckpointError, match="not a piploco run directory"):
        load_policy(tmp_path)
    with pytest.raises(CheckpointError, match="already holds checkpoints"):
        Run(tiny(run_dir))
    with pytest.raises(CheckpointError, match="config differs"):
        Run(tiny(run_dir, resume=True, seed=3))
    # A checkpoint written by another network shape: one clear line, nothing compiled.
    cfg = json.loads((run_dir / "config.json").read_text())
    other = tmp_path / "other"
    other.mkdir()
    (other / "checkpoints").symlink_to(run_dir / "checkpoints")
    cfg["ppo"]["actor_hidden"] = [32, 32]
    (other / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError) as err:
        load_policy(other)
    assert "\n" not in str(err.value)
    # Loading and refusing leave no orbax worker threads behind (they would race the CLI's parsing).
    assert not [t.name for t in threading.enumerate() if t.name.startswith("metadata_store")]
    assert main(["--preset", "cpu", "--ppo.num-envs", "-3"]) == 2
    # Trunk termination under the unrelaxed barrier (a GPU run diverged so): refused before anything is written.
    trunk = tmp_path / "trunk"
    assert main(["--preset", "cpu", "--env.termination", "trunk", "--run-dir", str(trunk)]) == 2
    assert not trunk.exists()


def test_non_finite_loss_or_a_blown_up_reward_stops_and_keeps_the_last_checkpoint(trained, tmp_path, capsys):
    """Iterations 1-10 train and are checkpointed; 11-20 come back with a non-finite loss, or with a
    finite mean reward per step of -1e9 (session 64's blow-up reached -4.7e11): the trainer stops on the
    metrics alone, before checkpointing them, the blown-up chunk still in history.json. With the check
    off (max_reward_per_step 0) the same chunks train through."""
    first: list = []  # one real chunk for every run below (the fixture compiled it), then its result again
    bad_loss = lambda m: dict(m, **{"train/policy_loss": m["train/policy_loss"] * np.nan})  # noqa: E731
    blown_up = lambda m: dict(m, **{"reward/total": m["reward/total"] * 0 - 1e9})  # noqa: E731
    for name, poison, limit, stops in (
        ("nan", bad_loss, 1e3, "non-finite"),
        ("blown", blown_up, 1e3, "the mean reward per step reached -1e+09 in iterations 10..20"),
        ("unchecked", blown_up, 0.0, None),
    ):
        run = Run(tiny(tmp_path / name, num_iterations=20, checkpoint_every=10, max_reward_per_step=limit))
        real, calls = run._chunk, []

        def chunk(ts, n, real=real, poison=poison, calls=calls):
            if not first:
                first.append(real(ts, n))
            calls.append(n)
            ts, metrics = first[0]
            return ts, poison(metrics) if len(calls) > 1 else metrics

        run._chunk = chunk
        if stops is None:
            assert run()["iterations"] == 20 and run.ckpt.latest_step() == 20
            continue
        with pytest.raises(SystemExit):
            run()
        assert stops in capsys.readouterr().err
        assert run.ckpt.latest_step() == 10
        history = json.loads((tmp_path / name / "history.json").read_text())
        assert [h["iteration"] for h in history] == ([10] if name == "nan" else [10, 20])
    with pytest.raises(ConfigError, match="max_reward_per_step must be >= 0"):
        tiny(tmp_path / "x", max_reward_per_step=-1.0).validate()


def test_evaluate_mjx_and_json(trained, tmp_path):
    """MJX evaluation of the trained run. The MuJoCo-C sim2sim and the video run in the quick-start
    notebook's test (tests/test_notebooks.py), on the same code path."""
    run_dir, _ = trained
    out = evaluate(EvalConfig(run_dir=str(run_dir), num_envs=8, seconds=2.0, json=str(tmp_path / "eval.json")))
    f = out["mjx"]
    assert np.isfinite(f["lin_rmse"]) and 0 <= f["lin_rmse"] < 5 and 0 <= f["yaw_rmse"] < 5
    assert 0.0 <= f["fall_rate"] <= 1.0 and f["tracked_steps"] > 0
    assert json.loads(Path(tmp_path / "eval.json").read_text())["mjx"]["robots"] == 8
    with pytest.raises(Exception, match="must end in"):
        evaluate(EvalConfig(run_dir=str(run_dir), video=str(tmp_path / "x.avi")))
    with pytest.raises(ConfigError, match="trained on flat ground"):  # before the rollout compiles
        evaluate(EvalConfig(run_dir=str(run_dir), sim2sim=True, sim2sim_terrain="train"))
    with pytest.raises(CheckpointError, match=f"seed_index 9 out of range: the run trained {SEEDS} seeds"):
        evaluate(EvalConfig(run_dir=str(run_dir), seed_index=9))  # one line, before any compile


def test_sim2sim_judges_a_cheaper_run_on_the_full_physics():
    """A run trained on a cheaper model (1 Newton iteration, no joint friction or limits) is judged in
    the C engine on the full one by default, and on its own with sim2sim_physics='run'; the MJX
    rollout's solve can be overridden too."""
    from piploco.config import EnvConfig
    from piploco.evaluate import FULL_SOLVER, eval_train_config, sim2sim_env_config

    cheap = EnvConfig(solver_iterations=1, ls_iterations=3, joint_frictionloss=False, joint_limits=False)
    full = sim2sim_env_config(cheap, "full")
    assert (full.solver_iterations, full.ls_iterations) == (
        FULL_SOLVER["solver_iterations"],
        FULL_SOLVER["ls_iterations"],
    )
    assert full.joint_frictionloss and full.joint_limits and full.terrain.kind == "flat"
    own = sim2sim_env_config(cheap, "run")
    assert (own.solver_iterations, own.ls_iterations, own.joint_frictionloss, own.joint_limits) == (1, 3, False, False)
    m = Go1Env(full).mj_model  # the C model itself: MuJoCo's converged solve, friction and limit rows
    assert (m.opt.iterations, m.opt.ls_iterations) == (100, 50) and m.opt.tolerance == pytest.approx(1e-8)
    assert np.all(m.dof_frictionloss[6:] > 0) and np.all(m.jnt_limited[1:])
    ev = EvalConfig(run_dir=".", solver_iterations=2)
    assert eval_train_config(TrainConfig(env=cheap), ev).env.solver_iterations == 2
    assert eval_train_config(TrainConfig(env=cheap), EvalConfig(run_dir=".")).env.solver_iterations == 1
    for bad, match in (({"sim2sim_physics": "c"}, "sim2sim_physics"), ({"solver_iterations": -1}, "solver_iterations")):
        with pytest.raises(ConfigError, match=match):
            EvalConfig(run_dir=".", **bad).validate()


def test_a_copied_out_policy_loads_and_reports_the_logged_level(trained, tmp_path):
    """What gpu_train.sh brings back (config, summary, latest policy only) is enough to evaluate."""
    import shutil

    from piploco.checkpoint import read_config
    from piploco.config import TerrainConfig
    from piploco.evaluate import training_terrain_level

    run_dir, _ = trained
    last = max(int(p.name) for p in (run_dir / "checkpoints").iterdir() if p.name.isdigit())
    copy = tmp_path / "copy"
    (copy / "checkpoints" / str(last)).mkdir(parents=True)
    for name in ("config.json", "summary.json"):
        shutil.copy(run_dir / name, copy / name)
    src = run_dir / "checkpoints" / str(last)
    shutil.copy(src / "_CHECKPOINT_METADATA", copy / "checkpoints" / str(last))
    shutil.copytree(src / "policy", copy / "checkpoints" / str(last) / "policy")
    _, policy = load_policy(copy)
    _, ref = load_policy(run_dir)
    chex.assert_trees_all_equal(policy, ref)
    cfg = read_config(copy)
    mixed = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, terrain=TerrainConfig(kind="mixed")))
    summary = json.loads((copy / "summary.json").read_text())
    summary["final"]["terrain_level"] = 3.25
    (copy / "summary.json").write_text(json.dumps(summary))
    assert training_terrain_level(str(copy), mixed) == 3.25


def test_the_cli_parses_while_another_thread_parses(tmp_path, monkeypatch):
    """tyro reads field docs with ast.parse. On CPython 3.11 the AST converter's recursion count is
    shared by all threads (cpython#106905): when a garbage collection mid-parse runs Python code (a
    finalizer, e.g. of a coroutine orbax left unawaited), another thread's parse can interleave and ours
    fails with "AST constructor recursion depth mismatch". Here a gc callback yields to such a thread;
    without the collector paused during parsing, every one of these parses failed on CPython 3.11.7."""
    import ast
    import gc
    import importlib.util
    import sys
    import time

    from piploco.config import cli

    main_thread, stop = threading.current_thread(), threading.Event()

    def churn():
        while not stop.is_set():
            try:
                ast.parse("x = (1 +\n 2)\n" * 50)
            except SystemError:
                pass  # this thread's own parse may lose; the CLI's must not

    def yield_mid_collection(phase, info):
        if phase == "start" and threading.current_thread() is main_thread:
            time.sleep(0.001)

    # tyro caches what it read per class, and parses the whole module of a nested config class.
    source = (
        "import dataclasses\n\n\n@dataclasses.dataclass(frozen=True)\nclass Inner:\n    n: int = 0\n"
        '    """A count."""\n\n\n@dataclasses.dataclass(frozen=True)\nclass Options:\n    inner: Inner = Inner()\n'
        + "".join(f"x{i} = [1, 2, (3, 4)]\n" for i in range(300))
    )
    thread = threading.Thread(target=churn, daemon=True)
    thread.start()
    gc.callbacks.append(yield_mid_collection)
    try:
        for i in range(5):
            name = f"piploco_cli_race_{i}"
            (tmp_path / f"{name}.py").write_text(source)
            spec = importlib.util.spec_from_file_location(name, tmp_path / f"{name}.py")
            module = importlib.util.module_from_spec(spec)
            monkeypatch.setitem(sys.modules, name, module)
            spec.loader.exec_module(module)
            assert cli(module.Options, args=["--inner.n", str(i)], description="test").inner.n == i
    finally:
        gc.callbacks.remove(yield_mid_collection)
        stop.set()
        thread.join()


def test_chunk_summary_logs_the_mean_over_seeds_with_per_seed_values_and_std():
    from piploco.train import chunk_summary

    # 3 seeds x 2 iterations of a chunk: seed means 1, 2 and 6 (the last seed's alone would be 6).
    metrics = {"reward/total": np.array([[0.5, 1.5], [2.0, 2.0], [5.0, 7.0]]), "x": np.ones((3, 2))}
    entry = chunk_summary(metrics, num_seeds=3)
    assert entry["reward/total"] == pytest.approx(3.0)
    assert entry["per_seed"]["reward/total"] == pytest.approx([1.0, 2.0, 6.0])
    assert entry["reward/total/seed_std"] == pytest.approx(np.std([1.0, 2.0, 6.0]))
    assert entry["x"] == 1.0 and entry["x/seed_std"] == 0.0
    single = chunk_summary({"reward/total": np.array([1.0, 3.0])}, num_seeds=1)
    assert single == {"reward/total": 2.0}


def test_training_spreads_the_first_episodes_over_the_episode_length(tmp_path):
    from piploco.trainer import Trainer

    cfg = tiny(tmp_path / "r", num_seeds=1)
    spread = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, random_initial_step=True))
    for config, random in ((cfg, False), (spread, True)):
        steps = np.asarray(fast_jit(Trainer(config).init)(jax.random.PRNGKey(0)).env_state.task.step)  # runs once
        if random:  # HIMLoco's init_at_random_ep_len: uniform over [0, episode steps)
            assert steps.min() >= 0 and steps.max() < config.env.episode_steps and len(set(steps)) > 20
        else:
            assert np.all(steps == 0)


def test_max_kl_holds_the_actor_critic_for_the_rest_of_the_iteration(tmp_path):
    from piploco.trainer import Trainer

    with pytest.raises(ConfigError, match="ppo.max_kl must be > 0"):
        dataclasses.replace(TrainConfig().ppo, max_kl=0.0).validate()
    cfg = tiny(tmp_path / "r", num_seeds=1)
    # 2 epochs x 2 minibatches; the first minibatch's KL is 0 up to rounding (the rollout's own actor), every
    # later one's is the first step's (~1e-3): past a limit of 1e-9 the actor-critic is held from the second on
    ppo = dataclasses.replace(cfg.ppo, num_envs=8, num_steps=4, num_minibatches=2, num_epochs=2, max_kl=1e-9)
    trainer = Trainer(dataclasses.replace(cfg, ppo=ppo))
    ts, metrics = fast_jit(lambda k: trainer.iteration(trainer.init(k)))(jax.random.PRNGKey(0))  # runs once
    assert float(metrics["train/kl_stopped"]) == 0.75  # held in 3 of the 4 minibatches
    adam_count = lambda opt: [int(s.count) for s in jax.tree.leaves(opt, is_leaf=lambda s: hasattr(s, "mu"))]  # noqa: E731
    assert adam_count(ts.opt_ac) == [1]  # one actor-critic step, its optimizer state held with it
    assert adam_count(ts.opt_im) == [4]  # the internal model is stepped on every minibatch


def test_the_time_limit_stops_before_a_chunk_that_would_end_past_it(trained, tmp_path, capsys):
    """A chunk runs uninterrupted, so the limit is judged before it: with chunks of 10 s (a fake clock),
    a 25 s limit stops at iteration 20 (a third chunk would end at 30 s) and a 30 s limit at 30, each on a
    checkpoint, its summary's wall clock within the limit."""
    first: list = []  # one real chunk for both runs (the fixture compiled it), then its result again
    for limit, stop in ((25.0, 20), (30.0, 30)):
        run = Run(tiny(tmp_path / f"t{limit:.0f}", num_iterations=50, time_limit_s=limit, checkpoint_every=0))
        real, clock = run._chunk, [0.0]

        def chunk(ts, n, real=real, clock=clock):
            if not first:
                first.append(real(ts, n))
            clock[0] += 10.0
            return first[0]

        run._chunk, run._clock = chunk, lambda clock=clock: clock[0]
        summary = run()
        assert summary["iterations"] == stop and run.ckpt.latest_step() == stop
        assert summary["wall_clock_s"] <= limit
        assert f"time limit {limit:.0f} s reached at iteration {stop}" in capsys.readouterr().err
