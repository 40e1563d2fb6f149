"""When and why: the per-step records of one extreme_command.py run (``--records``), summarized.

    python experiments/records_summary.py OUT/run.npz [--controller planner] [--result OUT/run.json] [--json F]

Prints and (``--json``) writes, for one controller of the run:
- per time window, the largest abs roll over the robots, when and on which robot;
- per robot, its peak abs roll and when;
- how far the applied command moves per step (norm of its change: p50 / p90 / p99 / max);
- for the planner, how often the plan is applied, how often that decision flips from one step to the
  next, and why the policy fallback acted: the model-error gate (with ``--result``, the run's own
  ``model_error_gate``), no advantage over the policy plan (with the gate passed), or another test
  (constraint violation, the tilt guard, feasibility; the records do not tell these apart);
- with ``--trace S``, per robot and per S-second window: its largest one-step model error (the
  planner's), largest abs pitch and roll, and when it fell (e.g. whether the model is surprised where
  a step-down tilts the robot, or only when a fallen robot re-spawns).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from piploco.config import EnvConfig

WINDOWS = ((0.0, 0.8), (0.8, 1.6), (1.6, 5.0), (5.0, 10.0))  # s; the 2/s ramp to (2, 2, 0.5) ends at 1 s


def summarize(rec: dict, dt: float, model_error_gate: float = 0.0, windows=WINDOWS) -> dict:
    """``rec``: one controller's records, {name: [steps, robots, ...]} (the ``CONTROLLER/`` prefix off)."""
    roll = np.abs(np.asarray(rec["roll"], np.float64))
    t = np.arange(roll.shape[0]) * dt
    out = {"windows": {}, "robots": []}
    for a, b in windows:
        m = (t >= a) & (t < b)
        if not m.any():
            continue
        i, j = np.unravel_index(roll[m].argmax(), roll[m].shape)
        out["windows"][f"{a:g}-{b:g} s"] = {
            "max_abs_roll": float(roll[m][i, j]),
            "at_s": float(t[m][i]),
            "robot": int(j),
        }
    for j in range(roll.shape[1]):
        out["robots"].append({"peak_abs_roll": float(roll[:, j].max()), "at_s": float(t[roll[:, j].argmax()])})
    jump = np.linalg.norm(np.diff(np.asarray(rec["command"], np.float64), axis=0), axis=-1)
    out["command_jump_p50_p90_p99_max"] = np.percentile(jump, [50, 90, 99, 100]).tolist()
    if "plan/used_plan" in rec:
        used = np.asarray(rec["plan/used_plan"], bool)
        rejected = ~used
        gate = (
            np.asarray(rec["plan/model_error"]) > model_error_gate if model_error_gate > 0 else np.zeros_like(rejected)
        )
        no_gain = (np.asarray(rec["plan/advantage"]) <= 0) & ~gate
        n = max(int(rejected.sum()), 1)
        out["plan_used"] = float(used.mean())
        out["decision_flips_per_step"] = float(np.mean(used[1:] != used[:-1]))
        out["fallback_because"] = {
            "model_error_gate": float((rejected & gate).sum() / n),
            "no_advantage": float((rejected & no_gain).sum() / n),
            "other_test": float((rejected & ~gate & ~no_gain).sum() / n),
        }
    return out


def trace(rec: dict, dt: float, every: float) -> dict:
    """Per ``every``-second window and robot: the largest model error (where recorded), abs pitch and abs
    roll, and each robot's fall times. {"window_start_s": [W], "model_error" / "abs_pitch" / "abs_roll":
    [robots][W], "falls_s": [robots][...]}."""
    k = max(int(round(every / dt)), 1)
    steps = np.asarray(rec["roll"]).shape[0]
    starts = list(range(0, steps, k))

    def peak(x):
        x = np.abs(np.asarray(x, np.float64))
        return [[float(x[i : i + k, j].max()) for i in starts] for j in range(x.shape[1])]

    out = {"window_start_s": [i * dt for i in starts], "abs_pitch": peak(rec["pitch"]), "abs_roll": peak(rec["roll"])}
    if "plan/model_error" in rec:
        out["model_error"] = peak(rec["plan/model_error"])
    fall = np.asarray(rec["fall"], bool)
    out["falls_s"] = [[float(i * dt) for i in np.where(fall[:, j])[0]] for j in range(fall.shape[1])]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("records", help="an extreme_command.py --records .npz")
    ap.add_argument("--controller", default="planner")
    ap.add_argument("--result", default="", help="the run's result JSON (its planner_config's model_error_gate)")
    ap.add_argument("--dt", type=float, default=None, help="the policy step, s (default: --result's, else the env's)")
    ap.add_argument("--trace", type=float, default=0.0, help="also the per-robot trace in windows of this many s")
    ap.add_argument("--json", default="", help="also write the summary here")
    args = ap.parse_args()
    try:
        with np.load(args.records) as z:
            prefix = f"{args.controller}/"
            rec = {k[len(prefix) :]: z[k] for k in z.files if k.startswith(prefix)}
        if "roll" not in rec:
            raise ValueError(f"{args.records} has no {args.controller!r} records")
        gate, dt = 0.0, EnvConfig().dt
        if args.result:  # the run's own gate, and its step: its seconds over the records' steps
            doc = json.loads(Path(args.result).read_text())
            gate, dt = float(doc["planner_config"]["model_error_gate"]), doc["seconds"] / rec["roll"].shape[0]
        dt = dt if args.dt is None else args.dt
        result = summarize(rec, dt, gate)
        if args.trace > 0:
            result["trace"] = trace(rec, dt, args.trace)
    except (OSError, ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    for name, w in result["windows"].items():
        print(f"{name:>10}: max abs roll {w['max_abs_roll']:.4f} at {w['at_s']:.2f} s (robot {w['robot']})")
    print("per robot:", " ".join(f"{r['peak_abs_roll']:.3f}@{r['at_s']:.2f}" for r in result["robots"]))
    print(
        "command change per step p50 / p90 / p99 / max:", np.round(result["command_jump_p50_p90_p99_max"], 3).tolist()
    )
    if "plan_used" in result:
        why = result["fallback_because"]
        print(f"plan applied {result['plan_used']:.3f}, decision flips {result['decision_flips_per_step']:.3f} a step")
        print(
            f"fallbacks: gate {why['model_error_gate']:.3f}, no advantage {why['no_advantage']:.3f}, "
            f"other {why['other_test']:.3f}"
        )
    if "trace" in result:
        tr = result["trace"]
        print("window start (s)   " + " ".join(f"{t:5.2f}" for t in tr["window_start_s"]))
        for j, falls in enumerate(tr["falls_s"]):
            print(f"robot {j}: falls at {[round(t, 2) for t in falls]} s")
            for name in ("model_error", "abs_pitch", "abs_roll"):
                if name in tr:
                    print(f"  max {name:<12} " + " ".join(f"{x:5.3f}" for x in tr[name][j]))
    if args.json:
        Path(args.json).write_text(
            json.dumps({"records": args.records, "controller": args.controller} | result, indent=2)
        )


if __name__ == "__main__":
    main()
