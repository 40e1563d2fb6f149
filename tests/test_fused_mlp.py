"""The fused Pallas MLP (`piploco.fused_mlp`) against flax's MLP, and the planner on it against XLA's.

On the CPU the kernel runs in Pallas' interpreter: these tests check its arithmetic (padding, blocks,
ELU, several MLPs on one input, batching over robots) and that it lowers to a Triton kernel for a
GPU (the lowering runs here; only Triton's own compile needs the GPU).
"""

from __future__ import annotations

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from piploco import fused_mlp as fm
from piploco.config import PLANNER_FORMS, ConfigError, ModelConfig, PlannerConfig
from piploco.deploy import model_fns
from piploco.go1.obs import ObsLayout
from piploco.internal_model import InternalModel
from piploco.networks import MLP
from piploco.planner import Planner, joint_position_limits, roll_pitch_bounds

from .conftest import fast_jit


def _mlp(hidden, out, fin, seed):
    net = MLP(hidden, out)
    params = net.init(jax.random.PRNGKey(seed), jnp.zeros(fin))
    # Nonzero biases, so that a bias read from the wrong block would show.
    return net, jax.tree.map(lambda x: x + 0.05 * jnp.sign(x), params)


def test_padded_widths_are_the_kernel_blocks():
    assert [fm.padded(n) for n in (1, 12, 16, 17, 45, 57, 64, 65, 128, 200, 512)] == [
        16, 16, 16, 32, 64, 64, 64, 128, 128, 256, 512,
    ]  # fmt: skip


@pytest.mark.parametrize("form, rows", [("scratch", 16), ("scratch", 32), ("resident", 16), ("split", 16)])
def test_two_mlps_on_one_input_equal_flax_on_every_row(form, rows):
    """Odd widths everywhere (input 13, hidden 80 and 33, outputs 5 and 1) and a row count that is no
    multiple of the tile: every padding path, against flax's MLP at float32 matmul precision, in both
    forms (the resident one's hidden blocks summed block by block into the next layer; the split one's
    partial sums added up by the next call)."""
    (n1, p1), (n2, p2) = _mlp((80, 33), 5, 13, 0), _mlp((80, 33), 1, 13, 1)
    x = jax.random.normal(jax.random.PRNGKey(2), (37, 13))
    with jax.default_matmul_precision("highest"):
        a, b = fm.fused_mlp(x, (fm.pack(p1), fm.pack(p2)), rows=rows, form=form)
        np.testing.assert_allclose(a, n1.apply(p1, x), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(b, n2.apply(p2, x), rtol=1e-5, atol=1e-5)
    assert a.shape == (37, 5) and b.shape == (37, 1) and float(jnp.std(b)) > 1e-3
    assert [o.shape for o in fm.fused_mlp(x[:0], (fm.pack(p1),))] == [(0, 5)]


@pytest.mark.parametrize("form", fm.FORMS)
def test_larger_blocks_compute_the_same_layers(form):
    """``block`` 128: a 256-wide layer in two 128 blocks each way, a 192-wide one in 64 blocks (the
    largest side dividing both), the narrow input and output whole: flax's MLP again. Four layers:
    the resident form's two pairs."""
    net, p = _mlp((200, 192, 40), 5, 13, 5)
    x = jax.random.normal(jax.random.PRNGKey(6), (21, 13))
    assert [fm._chunk(w, 128) for w in (16, 64, 192, 256)] == [16, 64, 64, 128]
    with jax.default_matmul_precision("highest"):
        got = fm.fused_mlp(x, (fm.pack(p),), block=128, form=form)[0]
        np.testing.assert_allclose(got, net.apply(p, x), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("form", fm.FORMS)
def test_vmapped_over_robots_and_bfloat16_weights(form):
    """vmap adds a grid axis (one robot per slice); bfloat16 weights compute each block in bfloat16
    and accumulate in float32, close to float32."""
    net, p = _mlp((64, 64), 7, 20, 3)
    x = jax.random.normal(jax.random.PRNGKey(4), (3, 40, 20))
    with jax.default_matmul_precision("highest"):
        got = jax.vmap(lambda xi: fm.fused_mlp(xi, (fm.pack(p),), form=form)[0])(x)
        np.testing.assert_allclose(got, net.apply(p, x), rtol=1e-5, atol=1e-5)
    half = fm.fused_mlp(x[0], (fm.pack(p, jnp.bfloat16),), form=form)[0]
    assert half.dtype == jnp.float32
    err = float(jnp.max(jnp.abs(half - got[0])) / jnp.max(jnp.abs(got[0])))
    assert 0 < err < 0.03


def test_bad_inputs_are_refused():
    _, p = _mlp((32,), 4, 10, 0)
    with pytest.raises(ValueError, match="power of two"):
        fm.fused_mlp(jnp.zeros((4, 10)), (fm.pack(p),), rows=24)
    with pytest.raises(ValueError, match="input width 30"):
        fm.fused_mlp(jnp.zeros((4, 30)), (fm.pack(p),))
    with pytest.raises(ValueError, match="block must be a positive multiple of 64, got 96"):
        fm.fused_mlp(jnp.zeros((4, 10)), (fm.pack(p),), block=96)
    with pytest.raises(ValueError, match="form must be one of"):
        fm.fused_mlp(jnp.zeros((4, 10)), (fm.pack(p),), form="registers")
    with pytest.raises(ConfigError, match="kernel_form"):
        PlannerConfig(kernel="pallas", kernel_form="registers").validate()
    with pytest.raises(ConfigError, match="kernel_block must be a positive multiple of 64, got 100"):
        PlannerConfig(kernel="pallas", kernel_block=100).validate()
    with pytest.raises(ConfigError, match="planner.kernel"):
        PlannerConfig(kernel="cuda").validate()
    with pytest.raises(ConfigError, match="kernel_rows"):
        PlannerConfig(kernel="pallas", kernel_rows=8).validate()


def test_the_fleet_preset_is_bfloat16_on_the_resident_kernels_on_a_gpu_only():
    """`PlannerConfig.fleet`: the measured fastest fleet setting on a GPU, the default planner elsewhere
    (off a GPU the kernels run in the interpreter), by default for jax's default backend, overrides on
    top, checked like any config."""
    assert PlannerConfig.fleet(horizon=5) == PlannerConfig.fleet(jax.default_backend(), horizon=5)
    gpu = PlannerConfig.fleet("gpu", horizon=5)
    assert (gpu.compute_dtype, gpu.kernel, gpu.kernel_form, gpu.kernel_rows, gpu.kernel_block) == (
        "bfloat16",
        "pallas",
        "resident",
        64,
        64,
    )
    assert gpu.horizon == 5 and gpu.fused_kernel == {"rows": 64, "block": 64, "form": "resident"}
    assert PlannerConfig.fleet("cpu", horizon=5) == PlannerConfig(horizon=5)
    with pytest.raises(ConfigError, match="backend 'gpu', 'cpu' or 'tpu', not 'cuda'"):
        PlannerConfig.fleet("cuda")
    with pytest.raises(ConfigError, match="kernel_rows must be a power of two >= 16, got 24"):
        PlannerConfig.fleet("gpu", kernel_rows=24)


def _triton_calls(rows: int, block: int, form: str) -> list[tuple[str, str]]:
    """The paper's [512, 256, 128] dynamics + reward pair on 530 rows, lowered for CUDA: each Triton
    call's (result count, grid_x)."""
    (_, p1), (_, p2) = _mlp((512, 256, 128), 45, 57, 0), _mlp((512, 256, 128), 1, 57, 1)
    f = jax.jit(lambda x: fm.fused_mlp(x, (fm.pack(p1), fm.pack(p2)), rows, block, interpret=False, form=form))
    text = f.trace(jnp.zeros((530, 57))).lower(lowering_platforms=("cuda",)).as_text()
    return re.findall(r":(\d+) = stablehlo.custom_call @__gpu\$xla.gpu.triton.*?grid_x = (\d+)", text)


def test_lowers_to_one_triton_kernel_for_a_gpu():
    """The paper's dynamics + reward networks lower, for CUDA, to one Triton call over 544 / 16 = 34
    programs (every op in the kernel body has a Triton lowering). The scratch form writes its 6
    hidden activations out beside the 2 outputs; the resident form only the outputs."""
    assert _triton_calls(16, 64, "scratch") == [("8", "34")]
    assert _triton_calls(64, 256, "scratch") == [("8", "9")]  # 544 / 64 programs, 256-wide blocks
    assert _triton_calls(16, 128, "resident") == [("2", "34")]
    assert _triton_calls(64, 256, "resident") == [("2", "9")]


def test_the_split_form_lowers_to_one_triton_kernel_per_pair_of_layers():
    """The split form spreads one robot's weights over the programs: per pair of layers one Triton call
    over (row tiles) x (the pair's first-layer column blocks) x (the two networks, which share it),
    34 x 8 x 2 for the [512, 256] pair at 16 rows and 64-wide blocks, then 34 x 2 x 2 for [128, out]
    reading the 8 partial sums; each program reads 1/8 (then 1/2) of one network's pair."""
    (_, p1), (_, p2) = _mlp((512, 256, 128), 45, 57, 0), _mlp((512, 256, 128), 1, 57, 1)
    f = jax.jit(lambda x: fm.fused_mlp(x, (fm.pack(p1), fm.pack(p2)), 16, 64, interpret=False, form="split"))
    text = f.trace(jnp.zeros((530, 57))).lower(lowering_platforms=("cuda",)).as_text()
    calls = [line for line in text.splitlines() if "@__gpu$xla.gpu.triton" in line]
    grids = [tuple(re.findall(r"grid_[xyz] = (\d+)", line)) for line in calls]
    assert grids == [("34", "8", "2"), ("34", "2", "2")]
    assert [re.search(r"%\d+:(\d+) = ", line).group(1) for line in calls] == ["2", "2"]  # one output per network
    operands = [len(re.search(r"triton\(([^)]*)\)", line).group(1).split(",")) for line in calls]
    assert operands == [8, 24]  # per network: the rows and 3 weights; 8 partial sums, their bias, 3 weights


def test_the_split_form_runs_unlike_networks_one_after_the_other():
    """Networks of different depths or block counts cannot share a split call: each runs its own
    chain of calls (2 + 1 and 2 + 2 calls, against 2 shared by like ones), with flax's results."""
    (n1, p1), (n2, p2) = _mlp((80, 33), 5, 13, 0), _mlp((200,), 3, 13, 1)  # 3 layers against 2
    (n3, p3) = _mlp((200, 33), 2, 13, 2)  # the first pair's blocks: 4 (256 / 64) against 2
    (n4, p4) = _mlp((100, 60), 1, 13, 3)  # like (80, 33) once padded: 2 blocks, then 1
    x = jax.random.normal(jax.random.PRNGKey(3), (19, 13))
    with jax.default_matmul_precision("highest"):
        for (na, pa), (nb, pb), calls in (((n1, p1), (n2, p2), 3), ((n1, p1), (n3, p3), 4), ((n1, p1), (n4, p4), 2)):
            f = lambda x, pa=pa, pb=pb: fm.fused_mlp(x, (fm.pack(pa), fm.pack(pb)), form="split")  # noqa: E731
            assert str(jax.make_jaxpr(f)(x)).count("pallas_call[") == calls
            a, b = f(x)
            np.testing.assert_allclose(a, na.apply(pa, x), rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose(b, nb.apply(pb, x), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("form", PLANNER_FORMS)
def test_planner_on_the_fused_kernels_plans_as_xla_does(form):
    """``kernel='pallas'`` (dynamics + reward and the cloned policy as fused kernels in the search and
    the final comparison) gives XLA's plan, returns and dreams, one robot and a vmapped pair, in
    either form."""
    im = InternalModel(ModelConfig(variant="nlm", hidden=(64, 32)), 45, 12)
    params = jax.tree.map(lambda x: x + 0.05 * jnp.sign(x), im.init(jax.random.PRNGKey(0)))
    layout = ObsLayout()
    cons = [joint_position_limits(layout), roll_pitch_bounds(layout)]
    cfg = PlannerConfig(horizon=4, iterations=2, num_samples=40, num_policy_samples=6, num_elites=8)
    out = []
    for kernel in ("xla", "pallas"):
        c = dataclasses.replace(cfg, kernel=kernel, kernel_form=form)
        pl = Planner(model_fns(im, fused=c.fused_kernel), 12, c, cons, layout.set_command)
        st = jax.tree.map(lambda x: jnp.stack([x, x]), pl.init_state())
        obs = jnp.zeros((2, 45)).at[:, 8].set(-1.0).at[1, 0].set(0.3)
        keys = jax.random.split(jax.random.PRNGKey(2), 2)
        plan = fast_jit(jax.vmap(pl.plan, in_axes=(None, 0, 0, None, 0)))
        with jax.default_matmul_precision("highest"):
            out.append(plan(params, st, obs, jnp.array([1.0, 0.3, 0.2]), keys))
    (a0, c0, _, i0), (a1, c1, _, i1) = out
    np.testing.assert_allclose(a0, a1, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(c0, c1, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(i0["return"], i1["return"], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(i0["dream"], i1["dream"], rtol=1e-4, atol=1e-4)
    with pytest.raises(ConfigError, match="policy_rows"):
        Planner(model_fns(im), 12, PlannerConfig(kernel="pallas"), cons, layout.set_command)


def _horizon_inputs(n: int, n_given: int, horizon: int, reference: bool = True, obs: int = 45, act: int = 12):
    """`fused_mlp.rollout`'s inputs for n rows (the first n_given with given actions, the rest the
    policy's plus noise) under slot writes like the Go1's (commands scaled into 3 slots, the last
    action into 12), and (``reference``) the step-by-step reference of the same dream."""
    width = 64
    (nd, pd), (npi, ppi) = _mlp((64, 32), obs, obs + act, 0), _mlp((64, 32), act, obs, 1)
    k = jax.random.split(jax.random.PRNGKey(3), 4)
    o0, cmd = jax.random.normal(k[0], (n, obs)), jax.random.normal(k[1], (n, 3))
    acts = jnp.concatenate(
        [jax.random.normal(k[2], (horizon, n_given, act)), 0.1 * jax.random.normal(k[3], (horizon, n - n_given, act))],
        1,
    )
    set_cmd = lambda o, c: o.at[..., 6:9].set(2.0 * c)  # noqa: E731
    set_la = lambda o, a: o.at[..., obs - act :].set(a)  # noqa: E731

    def dream(i):
        o, traj, taken = o0[i], [], []
        for t in range(horizon):
            o = set_cmd(o, cmd[i])
            a = jnp.clip(npi.apply(ppi, o) + acts[t, i], -1, 1) if i >= n_given else acts[t, i]
            traj.append(o), taken.append(a)
            o = set_la(o + nd.apply(pd, jnp.concatenate([o, a])), a)
        return jnp.stack(traj), jnp.stack(taken), set_cmd(o, cmd[i])

    ref = None
    if reference:
        with jax.default_matmul_precision("highest"):
            ref = [jnp.stack(x, 1 if j < 2 else 0) for j, x in enumerate(zip(*map(dream, range(n))))]
    z, c0 = jnp.zeros(obs), jnp.zeros(3)
    keep, keep_la = set_cmd(jnp.ones(obs), c0) - set_cmd(z, c0), set_la(jnp.ones(obs), jnp.zeros(act))
    place = jax.vmap(lambda e: set_la(z, e))(jnp.eye(act))
    wide = lambda x, v=0.0: jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, width - obs)], constant_values=v)  # noqa: E731
    args = (
        wide(o0),
        jnp.zeros((horizon, n, width)).at[..., obs : obs + act].set(acts),
        n_given,
        wide(jax.vmap(set_cmd)(jnp.zeros((n, obs)), cmd)),
        wide(keep, 1.0),
        wide(keep_la, 1.0),
        jnp.zeros((width, width)).at[obs : obs + act, :obs].set(place),
        jnp.zeros(width),
        fm.pack(pd),
        fm.shifted(fm.pack(ppi), obs, width),
        (-1.0, 1.0),
    )
    return args, ref


def test_the_horizon_kernel_dreams_every_row_as_the_step_loop_does():
    """`fused_mlp.rollout` takes each row through the whole horizon in one kernel: the command
    written before every step, a given row's actions or a policy row's clip(pi(o) + noise), the
    dynamics' residual and the last action written after it. 37 rows, 21 given (2 tiles of 16, the
    second part padding) and 16 policy rows, against flax's networks step by step; the padded
    columns stay zero."""
    args, (traj_r, acts_r, last_r) = _horizon_inputs(37, 21, 4)
    with jax.default_matmul_precision("highest"):
        traj, acts, last = fm.rollout(*args)
    np.testing.assert_allclose(traj[..., :45], traj_r, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(acts[..., 45:57], acts_r, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(last[:, :45], last_r, rtol=1e-4, atol=1e-4)
    assert float(jnp.abs(traj[..., 45:]).max()) == 0.0 and float(jnp.abs(acts[..., :45]).max()) == 0.0
    assert float(jnp.std(acts_r[:, 21:])) > 0.05  # the policy rows act: not just their noise
    with pytest.raises(ValueError, match="n_given must be in 0..37"):
        fm.rollout(args[0], args[1], 38, *args[3:])
    with pytest.raises(ValueError, match="policy's output must be 64 wide"):
        fm.rollout(*args[:9], fm.pack(_mlp((64, 32), 12, 45, 1)[1]), args[10])


def test_the_horizon_kernel_lowers_to_one_triton_call_for_a_gpu():
    """One robot's search dream at paper size (500 given rows, 30 policy rows, H = 10, [512, 256,
    128] networks) is one Triton call over 32 + 2 = 34 row tiles of 16 for the whole horizon."""
    args, _ = _horizon_inputs(530, 500, 10, reference=False)
    (_, pd), (_, ppi) = _mlp((512, 256, 128), 45, 57, 0), _mlp((512, 256, 128), 12, 45, 1)
    nets = (fm.pack(pd), fm.shifted(fm.pack(ppi), 45, 64))
    f = jax.jit(lambda *x: fm.rollout(*x[:2], 500, *x[2:], *nets, (-1.0, 1.0), interpret=False))
    text = f.trace(*args[:2], *args[3:8]).lower(lowering_platforms=("cuda",)).as_text()
    assert re.findall(r":(\d+) = stablehlo.custom_call @__gpu\$xla.gpu.triton.*?grid_x = (\d+)", text) == [("3", "34")]


def test_the_horizon_form_refuses_a_set_command_that_is_no_slot_write():
    """The 'horizon' kernel applies set_command and set_last_action as slot writes; the planner
    checks that they are before it plans (here: a command that scales the observation, not one
    written into it)."""
    im = InternalModel(ModelConfig(variant="nlm", hidden=(16,)), 45, 12)
    cfg = PlannerConfig(kernel="pallas", kernel_form="horizon")
    fns = model_fns(im, fused=cfg.fused_kernel)
    Planner(fns, 12, cfg, set_command=ObsLayout().set_command, obs_size=45)  # a slot write: accepted
    with pytest.raises(ConfigError, match="write slots"):
        Planner(fns, 12, cfg, set_command=lambda o, nu: o * (1.0 + nu.sum()), obs_size=45)
