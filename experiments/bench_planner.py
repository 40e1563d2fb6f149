"""Planner benchmark: latency (median, p99) and plans/s of the jitted constrained MPPI.

    python experiments/bench_planner.py [--batches 1 64 256 1024 4096] [--precision default highest bfloat16]
                                        [--other-batches 1 4096] [--sweep] [--unroll] [--repeats 30]
                                        [--max-fleet [--fleet-memory-gib G] [--fleet-step 256] [--fleet-headroom 0.03]
                                         [--fleet-fused]]
                                        [--fused-batches 1 4096 [--fused-rows 16 64] [--fused-form resident]
                                         [--fused-block 128]] [--out FILE]

One call plans for ``batch`` robots (``jax.vmap`` of `Planner.plan`) over the NLM Dreamer with the
paper's [512, 256, 128] networks and Table I settings, under joint-limit, roll/pitch and command
constraints. Weights are random: the cost does not depend on them. Every jitted function is warmed
up twice before timing; each timed call ends in ``block_until_ready``. The FLOPs of a plan come from
`flops_per_plan` (multiply-adds x 2 of every network evaluation); the device's dense matmul rate
is measured here, at the same matmul precision, on 8192^3 float32 products. ``--sweep`` adds a
sweep over M (samples) and H (horizon) at batch 1 and 1024. Each row also gives the time per
dependent model step (median / (iterations x horizon)) and the number of device kernels (fusions,
library calls, loops) in the compiled program: the profile behind the batch-1 latency.
``--max-fleet`` finds the largest batch that fits in the device memory free at that point (XLA's
compiled footprint, arguments + outputs + temporaries, is linear in the batch: two probes give the
line, a third compile checks the batch it predicts) and times it; on a CPU, ``--fleet-memory-gib``
gives the memory to fit; ``--fleet-fused`` fits it with the fused kernels (below) instead of XLA's.
``--fused-batches`` times ``PlannerConfig(kernel='pallas')`` (the policy and the dynamics + reward
networks as one fused Pallas kernel each per dreamed step, `piploco.fused_mlp`) at each ``--fused-rows``
tile (in ``--fused-form``, at ``--fused-block``: PlannerConfig's kernel_form and kernel_block), and first
checks its first actions against XLA's at each precision (``--kernel-error-batch`` robots, default 64; 0
skips the check, which in Pallas' CPU interpreter takes many minutes).
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import os
import re
import sys
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from piploco.config import PLANNER_FORMS, ConfigError, ModelConfig
from piploco.deploy import model_fns
from piploco.go1.obs import ObsLayout
from piploco.internal_model import InternalModel
from piploco.planner import (
    Planner,
    PlannerConfig,
    command_bounds,
    joint_position_limits,
    roll_pitch_bounds,
)
from piploco.profiling import compiled_footprint_bytes

OBS, ACT = 45, 12


def flops_per_plan(cfg: PlannerConfig, layer_sizes: dict[str, Sequence[int]]) -> float:
    """Multiply-adds x 2 of one plan, from each network's layer widths (input first, output last)."""

    def mlp(sizes):
        return 2 * sum(a * b for a, b in zip(sizes[:-1], sizes[1:]))

    dyn, rew, val, pol = (mlp(layer_sizes[k]) for k in ("dynamics", "reward", "value", "policy"))
    n_eval = cfg.num_samples + cfg.num_policy_samples
    # `evaluate_batch`: dynamics + reward on every candidate, the policy on the policy candidates.
    per_iter = n_eval * (cfg.horizon * (dyn + rew) + val) + cfg.num_policy_samples * cfg.horizon * pol
    anchor = cfg.horizon * (pol + dyn)  # the noise-free policy plan, every call
    final = 2 * (cfg.horizon * (dyn + rew) + val) + pol  # plan vs policy plan, and pi(o; nu)
    return float(cfg.iterations * per_iter + anchor + final)


def timed(fn, *args, repeats: int, warm: list | None = None) -> np.ndarray:
    t0 = time.perf_counter()
    for _ in range(2):
        jax.block_until_ready(fn(*args))
    if warm is not None:
        warm.append(time.perf_counter() - t0)
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        out.append(time.perf_counter() - t0)
    return np.asarray(out)


BF16 = "bfloat16"
"""``--precision bfloat16``: the planner's ``compute_dtype='bfloat16'`` (weights and activations),
against the bfloat16 matmul peak; 'default' and 'highest' are float32 matmul precisions."""


def _matmul_precision(precision: str) -> str:
    """The jax matmul precision of a ``--precision`` value (bfloat16 operands need none above default)."""
    return "default" if precision == BF16 else precision


def _setting(cfg: PlannerConfig, precision: str) -> tuple[PlannerConfig, str]:
    """(planner config, matmul precision) of a ``--precision`` value."""
    planner_cfg = dataclasses.replace(cfg, compute_dtype=BF16) if precision == BF16 else cfg
    return planner_cfg, _matmul_precision(precision)


def matmul_rate(precision: str, n: int = 8192) -> float:
    """Measured dense matmul FLOP/s at ``precision`` (n x n times n x n; float32, bfloat16 for 'bfloat16')."""
    dtype = jnp.bfloat16 if precision == BF16 else jnp.float32
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), dtype)
    b = jax.random.normal(jax.random.PRNGKey(1), (n, n), dtype)
    with jax.default_matmul_precision(_matmul_precision(precision)):
        f = jax.jit(lambda x, y: x @ y)
        t = timed(f, a, b, repeats=10)
    return 2 * n**3 / float(np.median(t))


FUSED_TRITON: dict = {}
"""`fused_mlp`'s num_warps / num_stages for the fused rows (``--fused-warps`` / ``--fused-stages``: Triton's
knobs, not PlannerConfig fields; empty: fused_mlp's defaults)."""


def make(cfg: PlannerConfig, hidden=(512, 256, 128), heads: str = "stacked"):
    """The planner over a random NLM Dreamer; ``heads`` 'stacked': the dynamics and reward networks
    in one batched matmul per layer (`InternalModel.dynamics_reward`, what `deploy.dreamer_fns`
    ships), 'separate': one network after the other (with ``cfg.kernel='pallas'`` the fused kernels
    run either way)."""
    im = InternalModel(ModelConfig(variant="nlm", hidden=hidden), OBS, ACT)
    params = im.init(jax.random.PRNGKey(0))
    layout = ObsLayout()
    cons = [joint_position_limits(layout), roll_pitch_bounds(layout), command_bounds([-2, -2, -1], [2, 2, 1])]
    fused = cfg.fused_kernel
    fns = model_fns(im, heads == "stacked", None if fused is None else fused | FUSED_TRITON)
    planner = Planner(fns, ACT, cfg, cons, layout.set_command)
    sizes = {
        "dynamics": (OBS + ACT, *hidden, OBS),
        "reward": (OBS + ACT, *hidden, 1),
        "value": (OBS, *hidden, 1),
        "policy": (OBS, *hidden, ACT),
    }
    return planner, params, flops_per_plan(cfg, sizes)


def batched_plan(planner: Planner):
    """`Planner.plan` for a batch of robots (one parameter set), jitted: what every row times."""
    return jax.jit(jax.vmap(planner.plan, in_axes=(None, 0, 0, 0, 0)))


def inputs(planner: Planner, batch: int):
    st = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), planner.init_state())
    obs = jnp.zeros((batch, OBS)).at[:, 8].set(-1.0)
    target = jnp.broadcast_to(jnp.array([2.0, 2.0, 0.5]), (batch, 3))
    keys = jax.random.split(jax.random.PRNGKey(1), batch)
    return st, obs, target, keys


KERNEL = re.compile(r"= [^=]*? (fusion|custom-call|while|conditional|sort)\(")


def compiled_stats(plan, *args) -> tuple[int, int | None]:
    """(kernel-launching instructions in the compiled HLO: fusions, library calls, loops, sorts; XLA's
    memory footprint of one call in bytes, None where the backend gives none), from one compile."""
    compiled = plan.lower(*args).compile()
    return len(KERNEL.findall(compiled.as_text())), compiled_footprint_bytes(compiled)


def bench(cfg: PlannerConfig, batch: int, precision: str, repeats: int, peak: float, heads: str = "stacked") -> dict:
    cfg, matmul = _setting(cfg, precision)
    planner, params, flops = make(cfg, heads=heads)
    plan = batched_plan(planner)
    args = inputs(planner, batch)
    warm: list = []
    with jax.default_matmul_precision(matmul):
        t = timed(plan, params, *args, repeats=repeats, warm=warm)
        kernels, footprint = compiled_stats(plan, params, *args)
    med = float(np.median(t))
    rate = flops * batch / med
    stats = jax.devices()[0].memory_stats() or {}  # None on the CPU
    return {
        "batch": batch,
        "samples": cfg.num_samples,
        "horizon": cfg.horizon,
        "unroll": cfg.unroll,
        "precision": precision,
        "heads": heads,
        "kernel": cfg.kernel,
        "kernel_rows": cfg.kernel_rows,
        "kernel_form": cfg.kernel_form,
        "kernel_block": cfg.kernel_block,
        "kernel_triton": FUSED_TRITON if cfg.kernel == "pallas" else None,
        "median_ms": 1e3 * med,
        "p99_ms": 1e3 * float(np.percentile(t, 99)),
        "plans_per_s": batch / med,
        "gflop_per_plan": flops / 1e9,
        "tflop_per_s": rate / 1e12,
        "fraction_of_matmul_peak": rate / peak,
        "us_per_model_step": 1e6 * med / (cfg.iterations * cfg.horizon),
        "hlo_kernels": kernels,
        "warmup_s": warm[0],
        # This row's program alone: arguments + outputs + temporaries - aliased (XLA's memory analysis).
        "footprint_gib": footprint / 2**30 if footprint is not None else None,
        # The device's peak bytes in use so far in this process (monotone over the rows; GPU only).
        "peak_memory_gib": stats.get("peak_bytes_in_use", float("nan")) / 2**30,
    }


def footprint_bytes(plan, planner: Planner, params, batch: int) -> int:
    """XLA's compiled footprint of one call at ``batch``: arguments + outputs + temporaries - aliased."""
    return compiled_footprint_bytes(plan.lower(params, *inputs(planner, batch)).compile())


def largest_fleet(cfg: PlannerConfig, precision: str, free_bytes: float, step: int = 256) -> dict:
    """The largest batch (a multiple of ``step``) whose compiled footprint fits in ``free_bytes``, from
    the line through the footprints at ``step`` and 4 x ``step`` robots, checked by compiling it
    (stepping down 5 % at a time while it does not fit). Compiles only; runs nothing."""
    probes = (step, 4 * step)
    cfg, matmul = _setting(cfg, precision)
    planner, params, _ = make(cfg)
    plan = batched_plan(planner)
    with jax.default_matmul_precision(matmul):
        (b0, b1), (f0, f1) = probes, [footprint_bytes(plan, planner, params, b) for b in probes]
        per_robot = (f1 - f0) / (b1 - b0)
        batch = max(step, int((free_bytes - (f0 - per_robot * b0)) / per_robot) // step * step)
        need = footprint_bytes(plan, planner, params, batch)
        while need > free_bytes and batch > step:
            batch = max(step, int(0.95 * batch) // step * step)
            need = footprint_bytes(plan, planner, params, batch)
    return {
        "batch": batch,
        "footprint_gib": need / 2**30,
        "free_gib": free_bytes / 2**30,
        "mib_per_robot": per_robot / 2**20,
    }


def time_fleet(cfg: PlannerConfig, fleet: dict, precision: str, repeats: int, peak: float, step: int) -> dict:
    """`bench` at ``fleet``'s batch; where running it still runs out of device memory (the footprint
    leaves out the allocator's fragmentation and the inputs made beside it), 5 % fewer robots at a time,
    each batch that failed listed in the row (``out_of_memory_at``)."""
    batch, failed = fleet["batch"], []
    while True:
        try:
            row = bench(cfg, batch, precision, repeats, peak)
            return dict(row, max_fleet=True, out_of_memory_at=failed)
        except jax.errors.JaxRuntimeError as e:
            if "RESOURCE_EXHAUSTED" not in str(e) or batch <= step:
                raise
            print(f"out of memory at {batch} robots: {str(e).splitlines()[0][:160]}", flush=True)
        failed.append(batch)
        batch = max(step, int(0.95 * batch) // step * step)
        gc.collect()  # the failed call's inputs


def first_actions(cfg: PlannerConfig, matmul: str, batch: int = 64) -> jax.Array:
    """The first actions [batch, A] of `make`'s planner (its random model is the same for every cfg) on
    `inputs`, at jax matmul precision ``matmul``."""
    planner, params, _ = make(cfg)
    with jax.default_matmul_precision(matmul):
        return batched_plan(planner)(params, *inputs(planner, batch))[0]


def precision_error(cfg: PlannerConfig, precision: str, batch: int = 64) -> float:
    """Max |first action| difference between ``precision`` and float32 ('highest') plans, same keys."""
    ref = first_actions(cfg, "highest", batch)
    return float(jnp.max(jnp.abs(ref - first_actions(*_setting(cfg, precision), batch))))


def kernel_error(cfg: PlannerConfig, fused: PlannerConfig, precision: str, batch: int = 64) -> float:
    """Max |first action| difference between the fused-kernel planner ``fused`` (``kernel='pallas'``) and
    the XLA planner ``cfg`` at ``precision``, same keys."""
    (cfg, matmul), (fused, _) = _setting(cfg, precision), _setting(fused, precision)
    return float(jnp.max(jnp.abs(first_actions(cfg, matmul, batch) - first_actions(fused, matmul, batch))))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batches", type=int, nargs="+", default=[1, 64, 256, 1024, 4096])
    p.add_argument("--precision", nargs="+", default=["default", "highest"], choices=["default", "highest", BF16])
    p.add_argument("--other-batches", type=int, nargs="+", default=None, help="batches for the 2nd+ precision")
    p.add_argument("--sweep", action="store_true")
    p.add_argument("--unroll", action="store_true", help="also time PlannerConfig(unroll=True)")
    p.add_argument("--unroll-batches", type=int, nargs="+", default=[1, 1024])
    p.add_argument("--no-precision-error", action="store_true")
    p.add_argument(
        "--kernel-error-batch",
        type=int,
        default=64,
        help="robots of the fused plans' first-action check against XLA's (0: skip it; in Pallas' CPU "
        "interpreter 64 robots take many minutes)",
    )
    p.add_argument(
        "--separate-heads-batches",
        type=int,
        nargs="*",
        default=[],
        help="also time these batches with the dynamics and reward networks applied one after the other (the "
        "A/B of the stacked heads; first precision)",
    )
    p.add_argument(
        "--fused-batches",
        type=int,
        nargs="*",
        default=[],
        help="also time these batches with kernel='pallas' (the fused MLP kernels; every --precision, every "
        "--fused-rows)",
    )
    p.add_argument("--fused-rows", type=int, nargs="+", default=[16], help="kernel_rows of the --fused-batches rows")
    p.add_argument(
        "--fused-form", default=PlannerConfig.kernel_form, choices=PLANNER_FORMS, help="kernel_form of the fused rows"
    )
    p.add_argument("--fused-block", type=int, default=PlannerConfig.kernel_block, help="kernel_block of the fused rows")
    p.add_argument(
        "--fused-warps", type=int, default=0, help="fused_mlp's num_warps for the fused rows (0: its default)"
    )
    p.add_argument(
        "--fused-stages", type=int, default=0, help="fused_mlp's num_stages for the fused rows (0: its default)"
    )
    p.add_argument("--fused-unroll", action="store_true", help="also time kernel='pallas' unrolled at batch 1")
    p.add_argument(
        "--max-fleet", action="store_true", help="find and time the largest batch that fits (first precision)"
    )
    p.add_argument(
        "--fleet-memory-gib", type=float, default=None, help="memory to fit the fleet in (default: the device's free)"
    )
    p.add_argument("--fleet-step", type=int, default=256, help="the largest fleet is a multiple of this")
    p.add_argument(
        "--fleet-fused",
        action="store_true",
        help="fit and time the largest fleet with kernel='pallas' (first --fused-rows, --fused-form, --fused-block)",
    )
    p.add_argument(
        "--fleet-headroom",
        type=float,
        default=0.03,
        help="fraction of the free memory the fleet leaves unused (the allocator's fragmentation)",
    )
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--out", default=None)
    args = p.parse_args()
    if args.max_fleet and args.fleet_memory_gib is None and jax.devices()[0].memory_stats() is None:
        p.error("--max-fleet on a device without memory_stats (the CPU) needs --fleet-memory-gib")
    if args.fleet_step < 1 or (args.fleet_memory_gib is not None and args.fleet_memory_gib <= 0):
        p.error("--fleet-step and --fleet-memory-gib must be positive")
    if not 0 <= args.fleet_headroom < 1:
        p.error(f"--fleet-headroom must be in [0, 1), got {args.fleet_headroom}")
    if args.fused_warps < 0 or args.fused_stages < 0:
        p.error("--fused-warps and --fused-stages must be >= 0")
    if args.kernel_error_batch < 0:
        p.error("--kernel-error-batch must be >= 0")
    FUSED_TRITON.update({k: v for k, v in (("num_warps", args.fused_warps), ("num_stages", args.fused_stages)) if v})
    base = PlannerConfig()
    # The fused rows' planners, one per --fused-rows tile (the first one also for the error, the unrolled
    # row and --fleet-fused), checked by PlannerConfig's own rules before anything compiles.
    fused_cfgs = [
        dataclasses.replace(
            base, kernel="pallas", kernel_rows=t, kernel_form=args.fused_form, kernel_block=args.fused_block
        )
        for t in args.fused_rows
    ]
    try:
        for fused in fused_cfgs:
            fused.validate()
    except ConfigError as e:
        p.error(f"--fused-rows / --fused-block: {e}")
    dev = jax.devices()[0]
    print(f"device: {dev.device_kind} ({jax.default_backend()}), jax {jax.__version__}", flush=True)
    peaks = {prec: matmul_rate(prec, 8192 if jax.default_backend() == "gpu" else 2048) for prec in args.precision}
    print("measured matmul TFLOP/s: " + ", ".join(f"{k} {v / 1e12:.1f}" for k, v in peaks.items()), flush=True)
    errors = {}
    if not args.no_precision_error:
        errors = {prec: precision_error(base, prec) for prec in args.precision if prec != "highest"}
    if (args.fused_batches or args.fused_unroll) and args.kernel_error_batch:  # the fused kernels against XLA's
        for prec in args.precision:  # same precision and keys
            errors[f"pallas_vs_xla_{prec}"] = kernel_error(base, fused_cfgs[0], prec, args.kernel_error_batch)
    if errors:
        print("max |first action - reference plan|: " + ", ".join(f"{k} {v:.2e}" for k, v in errors.items()))
    rows, fleet = [], None

    def save():  # after every row: a run cut short keeps what it measured
        if args.out:
            with open(args.out, "w") as f:
                out = {"device": dev.device_kind, "backend": jax.default_backend(), "jax": jax.__version__}
                out["command"] = " ".join(["python", *sys.argv])
                out["xla_flags"] = os.environ.get("XLA_FLAGS", "")  # read once at start: part of the command
                out.update(matmul_tflops={k: v / 1e12 for k, v in peaks.items()}, precision_error=errors, rows=rows)
                out.update(max_fleet=fleet)
                json.dump(out, f, indent=2)

    def add(row):
        rows.append(row)
        print(json.dumps(row), flush=True)
        save()

    for i, prec in enumerate(args.precision):
        for b in args.batches if i == 0 or args.other_batches is None else args.other_batches:
            add(bench(base, b, prec, args.repeats, peaks[prec]))
    if args.unroll:
        for b in args.unroll_batches:
            add(
                bench(
                    dataclasses.replace(base, unroll=True),
                    b,
                    args.precision[0],
                    args.repeats,
                    peaks[args.precision[0]],
                )
            )
    for b in args.separate_heads_batches:
        add(bench(base, b, args.precision[0], args.repeats, peaks[args.precision[0]], heads="separate"))
    for prec in args.precision:
        for fused in fused_cfgs:
            for b in args.fused_batches:
                add(bench(fused, b, prec, args.repeats, peaks[prec]))
    if args.fused_unroll:
        fused = dataclasses.replace(fused_cfgs[0], unroll=True)
        add(bench(fused, 1, args.precision[0], args.repeats, peaks[args.precision[0]]))
    if args.max_fleet:
        prec = args.precision[0]
        if args.fleet_memory_gib is not None:
            free = args.fleet_memory_gib * 2**30
        else:  # what this process has not taken yet, under the allocator's limit
            stats = dev.memory_stats()
            free = stats["bytes_limit"] - stats["bytes_in_use"]
        fcfg = fused_cfgs[0] if args.fleet_fused else base
        fleet = largest_fleet(fcfg, prec, free * (1 - args.fleet_headroom), args.fleet_step)
        print("largest fleet: " + json.dumps(fleet | {"kernel": fcfg.kernel}), flush=True)
        save()
        row = time_fleet(fcfg, fleet, prec, min(args.repeats, 5), peaks[prec], args.fleet_step)
        fleet.update(timed_batch=row["batch"], out_of_memory_at=row["out_of_memory_at"])
        add(row)
    if args.sweep:
        prec = args.precision[0]
        for b in (1, 1024):
            for m in (100, 250, 1000):
                add(bench(dataclasses.replace(base, num_samples=m), b, prec, args.repeats, peaks[prec]))
            for h in (5, 20):
                add(bench(dataclasses.replace(base, horizon=h), b, prec, args.repeats, peaks[prec]))
    head = f"{'batch':>6} {'M':>5} {'H':>3} {'precision':>9} {'median ms':>10} {'p99 ms':>8} "
    head += f"{'plans/s':>10} {'TFLOP/s':>8} {'peak %':>7} {'us/step':>8} {'kernels':>7} {'GiB':>7}  variant"
    print("\n" + head)
    for r in rows:
        flags = (
            ("unrolled", r["unroll"]),
            ("separate-heads", r["heads"] != "stacked" and r["kernel"] == "xla"),
            (f"pallas {r['kernel_form']} rows {r['kernel_rows']} block {r['kernel_block']}", r["kernel"] == "pallas"),
            ("largest fleet", "max_fleet" in r),
        )
        variant = " ".join(v for v, on in flags if on)
        print(
            f"{r['batch']:>6} {r['samples']:>5} {r['horizon']:>3} {r['precision']:>9} {r['median_ms']:>10.3f} "
            f"{r['p99_ms']:>8.3f} {r['plans_per_s']:>10,.0f} {r['tflop_per_s']:>8.2f} "
            f"{100 * r['fraction_of_matmul_peak']:>6.1f}% {r['us_per_model_step']:>8.1f} {r['hlo_kernels']:>7}"
            f" {r['footprint_gib'] if r['footprint_gib'] is not None else float('nan'):>7.3f}  {variant}"
        )


if __name__ == "__main__":
    main()
