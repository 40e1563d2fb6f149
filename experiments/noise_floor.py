"""The spread of extreme_command.py's figures over repeated runs: the noise floor of a comparison.

    python experiments/noise_floor.py OUT/policy_seed0_perturb*.json [--controller cloned_policy] [--json F]

Each JSON is one run of ``experiments/extreme_command.py`` (for a noise floor: the same ``--seed``, a
different ``--perturb-seed`` under a physically negligible ``--perturb``). Prints, per figure, the
minimum, median, maximum and standard deviation over the runs; ``--json`` also writes them, with the
runs' commands. A figure of another controller differs from this one's by more than its noise only
where it lies outside [min, max] of the runs.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

FIGURES = (
    "max_abs_roll",
    "max_abs_pitch",
    "max_abs_roll_last_half",
    "max_abs_pitch_last_half",
    "median_robot_max_abs_roll",
    "median_robot_max_abs_pitch",
    "rms_roll",
    "rms_pitch",
    "steps_within_0.1rad_of_a_limit",
    "min_joint_margin_rad",
    "falls",
)
OPTIONAL = ("survival",)  # the step-down's share of robots that never fell


def spread(runs: list[dict], controller: str) -> dict:
    """{figure: {min, median, max, std}} over ``runs`` (extreme_command.py results) for ``controller``."""
    missing = [i for i, r in enumerate(runs) if controller not in r]
    if missing:
        raise ValueError(f"runs {missing} have no {controller!r} results")
    rows = [r[controller] for r in runs]
    out = {}
    for name in FIGURES + tuple(k for k in OPTIONAL if all(k in row for row in rows)):
        v = np.array([row[name] for row in rows], float)
        out[name] = {
            "min": float(v.min()),
            "median": float(np.median(v)),
            "max": float(v.max()),
            "std": float(v.std(ddof=1)),
        }
    vel = np.array([row["vx_vy_wz_last_half"] for row in rows], float)
    out["vx_vy_wz_last_half"] = {"min": vel.min(0).tolist(), "max": vel.max(0).tolist()}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", help="extreme_command.py result JSONs")
    ap.add_argument("--controller", default="cloned_policy")
    ap.add_argument("--json", default="", help="also write the spread here")
    args = ap.parse_args()
    if len(args.runs) < 2:
        print("error: a spread needs at least two runs", file=sys.stderr)
        raise SystemExit(2)
    try:
        runs = [json.loads(Path(p).read_text()) for p in args.runs]
        result = spread(runs, args.controller)
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    print(f"{len(runs)} runs of {args.controller}")
    print(f"{'figure':>32} {'min':>7} {'median':>7} {'max':>7} {'std':>7}")
    for name in (k for k in result if k != "vx_vy_wz_last_half"):
        s = result[name]
        print(f"{name:>32} {s['min']:>7.3f} {s['median']:>7.3f} {s['max']:>7.3f} {s['std']:>7.4f}")
    v = result["vx_vy_wz_last_half"]
    print(f"{'vx / vy / wz, last half':>32} {np.round(v['min'], 3).tolist()} to {np.round(v['max'], 3).tolist()}")
    if args.json:
        doc = {"controller": args.controller, "runs": [r.get("command", "") for r in runs], "spread": result}
        Path(args.json).write_text(json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()
