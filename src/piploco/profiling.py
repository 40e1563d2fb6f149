"""Where a jitted program spends its time: a ``jax.profiler`` trace of a few calls, read back per op.

    report = profile(fn, args, repeats=3, scopes=("env_step", "internal_model", "ppo"))

``report["ops"]`` lists the compiled program's ops (fusions, library calls) by device time per call,
each with its named-scope path from the HLO metadata and its runs per call: an op in a loop body runs
once per iteration, and on a GPU each run is a kernel launch (``report["launches_per_call"]``: their
sum). ``report["scopes"]`` sums them by the first of ``scopes`` on that path (``jax.named_scope`` in
the code). The backward pass keeps the scope inside ``transpose(jvp(...))``, and a fusion carries
the scope of its root op.

The trace is the Chrome-format ``*.trace.json.gz`` that ``jax.profiler`` writes beside its xplane, so
nothing beyond jax is needed to read it. On a GPU the ops are the device plane's "XLA Ops" line
(kernel time). On a CPU they are the host thunks, which run on several threads at once, so their sum
can exceed the wall time.

``compiled_footprint_bytes(compiled)`` is the memory side: XLA's footprint of one call of a compiled
program (the benchmarks' fleet and training-program memory figures).
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import re
import tempfile
import time
from collections.abc import Sequence

import jax

_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s.*?\s([a-z][a-z0-9\-]*)\(")
_OP_NAME = re.compile(r'op_name="([^"]*)"')
# Ops that only run other ops: their events span their bodies' and would count them twice.
CONTAINERS = frozenset({"while", "conditional", "call", "async-start", "async-done"})


def op_names(hlo_text: str) -> dict[str, tuple[str, str]]:
    """HLO instruction name -> (opcode, ``op_name`` metadata: the JAX scope path), from compiled HLO text."""
    out = {}
    for line in hlo_text.splitlines():
        m = _INSTR.match(line)
        if m:
            name = _OP_NAME.search(line)
            out[m.group(1)] = (m.group(2), name.group(1) if name else "")
    return out


def scope_of(op_name: str, scopes: Sequence[str]) -> str:
    """The first of ``scopes`` that is a component of ``op_name`` (also inside jvp(...) / transpose(...))."""
    parts = set(re.split(r"[/()]", op_name))
    return next((s for s in scopes if s in parts), "other")


def read_trace(trace_dir: str, module: str | None = None) -> tuple[dict[str, float], dict[str, int], str]:
    """(total microseconds per HLO op, events per HLO op, which events were read) from the trace under
    ``trace_dir``. On a GPU an event is one kernel launch (an op inside a loop: one per iteration)."""
    paths = sorted(glob.glob(f"{trace_dir}/**/*.trace.json.gz", recursive=True))
    if not paths:
        raise FileNotFoundError(f"no *.trace.json.gz under {trace_dir}")
    events = json.load(gzip.open(paths[-1]))["traceEvents"]
    procs = {e["pid"]: e["args"]["name"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"}
    threads = {
        (e["pid"], e["tid"]): e["args"]["name"] for e in events if e.get("ph") == "M" and e.get("name") == "thread_name"
    }
    timed = [e for e in events if e.get("ph") == "X" and "dur" in e]
    device = {pid for pid, name in procs.items() if name.startswith("/device:")}

    def pick(pred):
        return [e for e in timed if pred(e)]

    chosen = pick(lambda e: e["pid"] in device and threads.get((e["pid"], e["tid"])) == "XLA Ops")
    source = "device XLA Ops"
    if not chosen:
        chosen = pick(lambda e: e["pid"] in device and "hlo_op" in e.get("args", {}))
        source = "device kernels"
    if not chosen:
        chosen = pick(lambda e: "hlo_op" in e.get("args", {}))
        source = "host thunks"
    totals: dict[str, float] = collections.defaultdict(float)
    counts: dict[str, int] = collections.defaultdict(int)
    for e in chosen:
        args = e.get("args", {})
        if module and args.get("hlo_module", module) != module:
            continue
        op = args.get("hlo_op", e["name"])
        totals[op] += float(e["dur"])
        counts[op] += 1
    return dict(totals), dict(counts), source


def profile(fn, args: tuple, repeats: int = 3, scopes: Sequence[str] = (), top: int = 25) -> dict:
    """Trace ``repeats`` calls of ``jax.jit(fn)(*args)`` (after two warm-ups) and report per op and scope."""
    compiled = jax.jit(fn).lower(*args).compile()
    text = compiled.as_text()
    module = re.match(r"HloModule\s+([\w.\-]+)", text)
    names = op_names(text)
    for _ in range(2):
        jax.block_until_ready(compiled(*args))
    with tempfile.TemporaryDirectory() as tmp:
        jax.profiler.start_trace(tmp)
        t0 = time.perf_counter()
        for _ in range(repeats):
            jax.block_until_ready(compiled(*args))
        wall = (time.perf_counter() - t0) / repeats
        jax.profiler.stop_trace()
        totals, counts, source = read_trace(tmp, module.group(1) if module else None)
    per_call = {op: us / repeats for op, us in totals.items() if names.get(op, ("",))[0] not in CONTAINERS}
    runs = {op: counts[op] / repeats for op in per_call}
    total = sum(per_call.values())
    by_scope: dict[str, float] = collections.defaultdict(float)
    for op, us in per_call.items():
        by_scope[scope_of(names.get(op, ("", ""))[1], scopes)] += us
    ranked = sorted(per_call.items(), key=lambda kv: -kv[1])
    return {
        "device": jax.devices()[0].device_kind,
        "source": source,
        "wall_us_per_call": wall * 1e6,
        "op_us_per_call": total,
        "num_ops_timed": len(per_call),
        "launches_per_call": sum(runs.values()),
        "scopes": {
            s: {"us": us, "share": us / max(total, 1e-9)} for s, us in sorted(by_scope.items(), key=lambda kv: -kv[1])
        },
        "ops": [
            {
                "op": op,
                "opcode": names.get(op, ("", ""))[0],
                "us": us,
                "runs": runs[op],
                "share": us / max(total, 1e-9),
                "scope": scope_of(names.get(op, ("", ""))[1], scopes),
                "op_name": names.get(op, ("", ""))[1],
            }
            for op, us in ranked[:top]
        ],
    }


def compiled_footprint_bytes(compiled) -> int | None:
    """XLA's memory footprint of one call of a compiled program (``jax.jit(f).lower(...).compile()``):
    arguments + outputs + temporaries - aliased (donated) buffers; None where the backend gives no
    memory analysis."""
    m = compiled.memory_analysis()
    if m is None:
        return None
    return m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes - m.alias_size_in_bytes


def format_report(name: str, report: dict, top: int = 12) -> str:
    wall, ops = report["wall_us_per_call"] / 1e3, report["op_us_per_call"] / 1e3
    head = f"== {name} on {report['device']} ({report['source']}): wall {wall:.2f} ms per call"
    lines = [
        f"{head}, ops {ops:.2f} ms over {report['num_ops_timed']} ops, {report['launches_per_call']:.0f} runs",
        "   by scope: " + ", ".join(f"{s} {v['share']:.0%}" for s, v in report["scopes"].items()),
    ]
    for o in report["ops"][:top]:
        head = f"   {o['us'] / 1e3:9.3f} ms {o['share']:6.1%} x{o['runs']:<5g}"
        lines.append(f"{head} {o['op']:<32} {o['scope']:<14} {o['op_name'][-64:]}")
    return "\n".join(lines)
