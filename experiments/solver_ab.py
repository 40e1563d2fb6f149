"""Summarize an equal-budget A/B of training runs (issue 14's cheaper solve): a markdown table and curves.

Reads a results folder laid out as `gpu_train.sh` returns it plus `piploco.evaluate --json` files:

    NAME_history.json, NAME_summary.json   each run (the history's chunks, the summary's wall clock)
    eval_NAME.json                          its evaluation (its own MJX solve; sim2sim on the full C model)
    eval_NAME_mjx4.json                     optional: MJX under the default 4 Newton iterations
                                            (--solver-iterations 4; a run trained with 4 shows its own solve)

and prints one row per run: iterations, training steps/s, return, terrain level and fell share of the
last chunk, then lin / yaw RMSE, trunk rate and falls of each evaluation found. `--png` draws return and
terrain level against iteration for every run.

    python experiments/solver_ab.py experiments/results/s55_solver --png experiments/results/s55_solver/ab_curves.png
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def load(folder: Path) -> dict:
    runs = {}
    for hist in sorted(folder.glob("*_history.json")):
        name = hist.name[: -len("_history.json")]
        history = json.loads(hist.read_text())
        if not history:
            raise SystemExit(f"{hist}: empty history")
        summary_path = folder / f"{name}_summary.json"
        run = {"history": history, "summary": json.loads(summary_path.read_text()) if summary_path.exists() else {}}
        for key, path in (("eval", folder / f"eval_{name}.json"), ("eval_mjx4", folder / f"eval_{name}_mjx4.json")):
            if path.exists():
                run[key] = json.loads(path.read_text())
        runs[name] = run
    if not runs:
        raise SystemExit(f"{folder}: no NAME_history.json files")
    return runs


def fmt(x, digits: int = 3) -> str:
    return "" if x is None else f"{x:.{digits}f}"


def rates(block: dict | None) -> str:
    """lin / yaw RMSE, trunk rate and falls of one evaluation block ('' where it did not run)."""
    if not block:
        return ""
    cells = [fmt(block["lin_rmse"]), fmt(block["yaw_rmse"]), fmt(block["trunk_rate_rms"])]
    return " / ".join(cells + [f"{100 * block['fall_rate']:.1f} %"])


def table(runs: dict) -> str:
    head = (
        "| run | Newton its | iterations | steps/s (median chunk) | return | terrain | fell share |"
        " MJX own solve: lin / yaw / trunk / falls | MJX 4 its: lin / yaw / trunk / falls |"
        " full C model: lin / yaw / trunk / falls |"
    )
    lines = [head, "|---|" + "---:|" * 6 + "---|---|---|"]
    for name, r in runs.items():
        last = r["history"][-1]
        ev = r.get("eval", {})
        its = ev.get("mjx", {}).get("solver_iterations", "")
        cells = [
            name,
            str(its),
            str(last["iteration"]),
            f"{r['summary'].get('steps_per_second_median', last.get('perf/steps_per_second', 0)):,.0f}",
            fmt(last["episode/mean_return"], 2),
            fmt(last["terrain_level"], 2),
            fmt(last["episode/mean_fall"], 2),
            rates(ev.get("mjx")),
            rates(ev.get("mjx") if its == 4 else r.get("eval_mjx4", {}).get("mjx")),
            rates(ev.get("sim2sim")),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot(runs: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for name, r in runs.items():
        its = [c["iteration"] for c in r["history"]]
        axes[0].plot(its, [c["episode/mean_return"] for c in r["history"]], label=name)
        axes[1].plot(its, [c["terrain_level"] for c in r["history"]], label=name)
    for ax, label in zip(axes, ("mean episode return", "terrain level")):
        ax.set_xlabel("iteration")
        ax.set_ylabel(label)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("--png", type=Path, default=None, help="write the curves here")
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    if not args.folder.is_dir():
        raise SystemExit(f"no such folder: {args.folder}")
    runs = load(args.folder)
    print(table(runs), end="")
    if args.png:
        plot(runs, args.png)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
