"""The paper's training tables and curves: Table II (internal model x horizon), Table III (observation
noise) and Fig. 3 (training curves), with the paper's values beside ours.

    python experiments/reproduce.py [--what table2 table3] [--full | --robots N --iterations N --seeds N]
        [--variants himloco nlm plm flm] [--horizons 1 5 10] [--noise low medium high]
        [--preset paper|cpu] [--time-limit-s S] [--resume] [--out DIR]

Every cell is one `piploco.train` run of the preset with that cell's variant, horizon and noise level;
its seeds are vmapped in one program (`num_seeds`). The paper's protocol is 4096 robots, 2000 iterations
(HIMLoco's 100 steps each) and 5 seeds: ``--full``. Without it the protocol is reduced and recorded as
such (default 4096 robots, 200 iterations, 3 seeds). A cell's "return" is the mean episode return
(``episode/mean_return``; ``--return task``: ``episode/mean_task_return``, without the barrier term) of
its last logged chunk, per seed (none where no episode ended in it); the
table gives mean +- std over seeds.

Writes into ``--out`` (default runs/reproduce): ``cells/<cell>/`` (each run directory; a cell whose
``summary.json`` exists is reused, so an interrupted driver picks up where it stopped; with ``--resume``
a cell that stopped short of ``--iterations``, cut by ``--time-limit-s`` or run at fewer iterations,
continues from its last checkpoint: a time-cut slice grows over several runs of the driver),
``reproduce.json`` (protocol, per-seed returns, mean, std, the paper's value), ``reproduce.md`` (the
tables) and ``fig3.png`` (return against iteration per Table II cell, mean +- std over seeds).
Bad arguments give one line and exit code 2 before anything compiles.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from piploco.checkpoint import CheckpointError
from piploco.config import ConfigError, TrainConfig
from piploco.train import PRESETS, Run

PAPER_TABLE2 = {  # final return after 2k iterations, 5 seeds (mean, std); the paper's Table II
    ("himloco", 1): (8.59, 0.30),
    ("nlm", 1): (9.52, 0.38),
    ("nlm", 5): (9.69, 0.28),
    ("nlm", 10): (9.58, 0.60),
    ("plm", 1): (9.37, 0.62),
    ("plm", 5): (9.75, 0.54),
    ("plm", 10): (8.80, 0.29),
    ("flm", 1): (8.22, 0.38),
    ("flm", 5): (8.13, 0.83),
    ("flm", 10): (8.84, 0.48),
}
PAPER_TABLE3 = {  # (variant, noise) -> (mean, std); the paper's Table III (NLM and PLM at H = 5)
    ("himloco", "low"): (8.96, 0.24),
    ("himloco", "medium"): (8.79, 0.72),
    ("himloco", "high"): (1.73, 5.88),
    ("nlm", "low"): (9.62, 0.30),
    ("nlm", "medium"): (8.94, 0.48),
    ("nlm", "high"): (8.16, 1.13),
    ("plm", "low"): (9.84, 0.55),
    ("plm", "medium"): (8.23, 0.33),
    ("plm", "high"): (7.99, 0.37),
}
TABLE3_HORIZON = 5
FULL = {"robots": 4096, "iterations": 2000, "seeds": 5}
REDUCED = {"robots": 4096, "iterations": 200, "seeds": 3}
RETURNS = {"full": "episode/mean_return", "task": "episode/mean_task_return"}
"""``--return``: the whole episode return, or the return without the barrier term (what the barrier
paper's code logs as its return)."""


def table3_horizon(variant: str) -> int:
    """Table III's horizon: HIMLoco's latent predicts one step, the Dreamers dream H = 5."""
    return 1 if variant == "himloco" else TABLE3_HORIZON


@dataclasses.dataclass(frozen=True)
class Cell:
    variant: str
    horizon: int
    noise: str

    @property
    def name(self) -> str:
        return f"{self.variant}_h{self.horizon}_{self.noise}"


def cells_for(what: list[str], variants: list[str], horizons: list[int], noises: list[str], base_noise: str):
    """Table II cells (HIMLoco only at H = 1, its latent's horizon) and Table III cells (H = 5), in order,
    each once."""
    cells: list[Cell] = []
    if "table2" in what:
        for v in variants:
            for h in [1] if v == "himloco" else horizons:
                cells.append(Cell(v, h, base_noise))
    if "table3" in what:
        for v in [v for v in variants if v in ("himloco", "nlm", "plm")]:
            for n in noises:
                cells.append(Cell(v, table3_horizon(v), n))
    return list(dict.fromkeys(cells))


def cell_config(base: TrainConfig, cell: Cell, protocol: dict, out: Path, args) -> TrainConfig:
    model = dataclasses.replace(base.model, variant=cell.variant, horizon=cell.horizon)
    env = dataclasses.replace(base.env, noise_level=cell.noise)
    if model.history_len > env.history_len:  # FLM's window is its horizon
        env = dataclasses.replace(env, history_len=model.history_len)
    cfg = dataclasses.replace(
        base,
        env=env,
        model=model,
        ppo=dataclasses.replace(base.ppo, num_envs=protocol["robots"]),
        num_iterations=protocol["iterations"],
        num_seeds=protocol["seeds"],
        seed=args.seed,
        log_every=args.log_every,
        checkpoint_every=0,
        run_dir=str(out / "cells" / cell.name),
        progress=False,
        tensorboard=False,
        time_limit_s=args.time_limit_s,
    )
    cfg.validate()
    cfg.check_trainable()  # every cell, before the first trains
    return cfg


def seed_returns(run_dir: Path, seeds: int, metric: str = RETURNS["full"]) -> tuple[list[int], np.ndarray]:
    """(iterations [C], returns [C, seeds]) of a finished cell's history."""
    history = json.loads((run_dir / "history.json").read_text())
    its = [h["iteration"] for h in history]
    if seeds > 1:
        returns = np.array([h["per_seed"][metric] for h in history])
        ended = np.array([h["per_seed"]["episode/count"] for h in history])
    else:
        returns = np.array([[h[metric]] for h in history])
        ended = np.array([[h["episode/count"]] for h in history])
    return its, np.where(ended > 0, returns, np.nan)  # no episode ended in a chunk: no return


def seed_stats(x: np.ndarray) -> tuple[float | None, float | None]:
    """(mean, std) over the seeds whose return is not nan (None, None where none is)."""
    if not np.isfinite(x).any():
        return None, None
    return float(np.nanmean(x)), float(np.nanstd(x))


def run_cell(cfg: TrainConfig, metric: str = RETURNS["full"], resume: bool = False) -> dict:
    """Train the cell (a finished one is reused; with ``resume`` one that stopped short of
    ``cfg.num_iterations``, cut by the time limit or run at fewer iterations, continues from its last
    checkpoint) and read its returns."""
    run_dir = Path(cfg.run_dir)
    summary_path = run_dir / "summary.json"
    done = json.loads(summary_path.read_text())["iterations"] if summary_path.is_file() else None
    if done is None or (resume and done < cfg.num_iterations):
        t0 = time.time()
        if done is not None:
            print(f"  resuming at iteration {done} of {cfg.num_iterations}", flush=True)
        Run(dataclasses.replace(cfg, resume=done is not None))()
        print(f"  trained in {time.time() - t0:.0f} s", flush=True)
    summary = json.loads(summary_path.read_text())
    its, returns = seed_returns(run_dir, cfg.num_seeds, metric)
    final = returns[-1]
    mean, std = seed_stats(final)
    return {
        "run_dir": str(run_dir),
        "iterations_done": summary["iterations"],
        "wall_clock_s": summary["wall_clock_s"],
        "final_return_per_seed": [None if np.isnan(x) else float(x) for x in final],
        "final_return_mean": mean,
        "final_return_std": std,
        "curve_iterations": its,
        "curve_return_per_seed": np.where(np.isnan(returns), None, returns).tolist(),
    }


def fmt(mean: float | None, std: float | None) -> str:
    return "no episode ended" if mean is None else f"{mean:.2f} ± {std:.2f}"


def table_cell(result: dict | None, paper: tuple[float, float] | None, iterations: int | None = None) -> str:
    """One table cell: ours / the paper's; ours names its iterations where a time limit ended the cell
    before the protocol's ``iterations``."""
    ours = fmt(result["final_return_mean"], result["final_return_std"]) if result else "not run"
    done = result.get("iterations_done") if result else None
    if result and iterations is not None and done is not None and done != iterations:
        ours += f" ({done} it)"
    return f"{ours} / {fmt(*paper) if paper else 'not in the paper'}"


def at_iteration(result: dict, iteration: int) -> dict:
    """``result`` with its final return replaced by the last logged chunk at or before ``iteration``
    (mean and std over the seeds whose episodes ended in it), and ``iterations_done`` by that chunk's."""
    its = result["curve_iterations"]
    i = max((j for j, it in enumerate(its) if it <= iteration), default=None)
    if i is None:
        return result | {"final_return_mean": None, "final_return_std": None, "iterations_done": iteration}
    mean, std = seed_stats(np.array(result["curve_return_per_seed"][i], float))  # None -> nan
    return result | {"final_return_mean": mean, "final_return_std": std, "iterations_done": its[i]}


def table2_lines(title: str, by: dict, variants: list[str], horizons: list[int], noise: str, iterations=None):
    """One Table II: its title, header and a row per variant (``by``: (variant, horizon, noise) -> result;
    ``iterations``: the protocol's, to mark cells a time limit ended before it)."""
    lines = [title, "", "| model | " + " | ".join(f"H = {h}" for h in horizons) + " |"]
    lines.append("|---|" + "---|" * len(horizons))
    for v in variants:
        row = [table_cell(by.get((v, h, noise)), PAPER_TABLE2.get((v, h)), iterations) for h in horizons]
        lines.append(f"| {v} | " + " | ".join(row) + " |")
    return lines + [""]


def tables(results: dict, protocol: dict, horizons: list[int], noises: list[str]) -> str:
    by = {(r["variant"], r["horizon"], r["noise"]): r for r in results.values()}
    base_noise = protocol["table2_noise"]
    lines = [
        f"Protocol: {protocol['robots']} robots, {protocol['iterations']} iterations of {protocol['steps']} steps, "
        f"{protocol['seeds']} seeds"
        + (
            f", at most {protocol['time_limit_s_per_cell']:.0f} s per cell"
            if protocol.get("time_limit_s_per_cell")
            else ""
        )
        + f" ({protocol['kind']}; the paper: 4096 robots, 2000 iterations, 5 seeds), "
        f"preset {protocol['preset']}, on {protocol['device']}. Each cell: ours / the paper's (final return, "
        f"`{protocol['return_metric']}`, mean ± std over seeds).",
        "",
    ]
    variants = list(dict.fromkeys(r["variant"] for r in results.values()))
    table2 = [r for r in results.values() if r["noise"] == base_noise]
    if table2:
        # Every horizon asked for, plus those of the cells trained: HIMLoco runs at H = 1 only (its single
        # Table II cell), so a slice such as --variants himloco nlm --horizons 5 shows it in an H = 1 column.
        horizons = sorted(set(horizons) | {r["horizon"] for r in table2})
        title = "Table II (noise " + base_noise + ")"
        lines += table2_lines(title, by, variants, horizons, base_noise, protocol["iterations"])
        done = {r.get("iterations_done") for r in table2} - {None}
        if len(done) > 1 and all("curve_iterations" in r for r in table2):
            # A time limit ended the cells at different iterations: the same table at the fewest any
            # reached, where every cell has had the same samples.
            common = min(done)
            at = {key: at_iteration(r, common) for key, r in by.items() if r["noise"] == base_noise}
            title = f"Table II at iteration {common}, the fewest any cell reached (the same samples per cell)"
            lines += table2_lines(title, at, variants, horizons, base_noise)
    t3 = [(v, n) for v in variants for n in noises if (v, table3_horizon(v), n) in by]
    if t3 and any(n != base_noise for _, n in t3):
        lines += [f"Table III (NLM, PLM at H = {TABLE3_HORIZON})", "", "| model | " + " | ".join(noises) + " |"]
        lines.append("|---|" + "---|" * len(noises))
        for v in dict.fromkeys(v for v, _ in t3):
            row = [
                table_cell(by.get((v, table3_horizon(v), n)), PAPER_TABLE3.get((v, n)), protocol["iterations"])
                for n in noises
            ]
            lines.append(f"| {v} | " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def plot(results: dict, path: Path, base_noise: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for name, r in results.items():
        if r["noise"] != base_noise:
            continue
        its = np.asarray(r["curve_iterations"])
        ret = np.asarray(r["curve_return_per_seed"], float)  # None (no episode ended) -> nan
        with warnings.catch_warnings():  # chunks in which no seed's episode ended stay gaps
            warnings.simplefilter("ignore", RuntimeWarning)
            m, s = np.nanmean(ret, 1), np.nanstd(ret, 1)
        ax.plot(its, m, label=name)
        ax.fill_between(its, m - s, m + s, alpha=0.2)
    ax.set_xlabel("iteration")
    ax.set_ylabel("mean episode return")
    ax.set_title("Fig. 3: training curves (mean ± std over seeds)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def parse(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--what", nargs="+", choices=["table2", "table3"], default=["table2", "table3"])
    ap.add_argument("--full", action="store_true", help="the paper's protocol: 4096 robots, 2000 iterations, 5 seeds")
    ap.add_argument("--robots", type=int, default=None)
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument(
        "--variants", nargs="+", choices=["himloco", "nlm", "plm", "flm"], default=["himloco", "nlm", "plm", "flm"]
    )
    ap.add_argument("--horizons", nargs="+", type=int, default=[1, 5, 10])
    ap.add_argument("--noise", nargs="+", choices=["low", "medium", "high"], default=["low", "medium", "high"])
    ap.add_argument("--preset", choices=sorted(PRESETS), default="paper")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--log-every", type=int, default=10)
    ap.add_argument("--time-limit-s", type=float, default=0.0, help="per cell (0: none); the protocol records it")
    ap.add_argument(
        "--return",
        dest="return_kind",
        choices=sorted(RETURNS),
        default="full",
        help="the episode return (full) or the return without the barrier term (task)",
    )
    ap.add_argument(
        "--resume",
        action="store_true",
        help="continue every cell that stopped short of --iterations (a --time-limit-s cut it, or it ran at "
        "fewer) from its last checkpoint, instead of reusing it as it is; the time limit applies again",
    )
    ap.add_argument("--out", default="runs/reproduce")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse(sys.argv[1:] if argv is None else argv)
    import jax

    base = PRESETS[args.preset]
    protocol = dict(FULL if args.full else REDUCED)
    for k in ("robots", "iterations", "seeds"):
        if getattr(args, k) is not None:
            protocol[k] = getattr(args, k)
    protocol.update(
        kind="full" if protocol == FULL and not args.time_limit_s else "reduced",
        steps=base.ppo.num_steps,
        preset=args.preset,
        table2_noise=base.env.noise_level,
        time_limit_s_per_cell=args.time_limit_s,
        device=str(jax.devices()[0].device_kind),
        seed=args.seed,
        return_metric=RETURNS[args.return_kind],
    )
    out = Path(args.out)
    cells = cells_for(args.what, args.variants, args.horizons, args.noise, base.env.noise_level)
    try:
        if any(h < 1 for h in args.horizons):
            raise ConfigError(f"--horizons must be >= 1, got {args.horizons}")
        configs = [(c, cell_config(base, c, protocol, out, args)) for c in cells]  # every cell checked first
        out.mkdir(parents=True, exist_ok=True)
        results_path = out / "reproduce.json"
        results: dict = {}
        for cell, cfg in configs:
            print(f"== {cell.name}: {protocol['seeds']} seeds x {protocol['robots']} robots", flush=True)
            r = run_cell(cfg, protocol["return_metric"], args.resume)
            paper = PAPER_TABLE2.get((cell.variant, cell.horizon)) if cell.noise == base.env.noise_level else None
            paper3 = PAPER_TABLE3.get((cell.variant, cell.noise))
            results[cell.name] = dataclasses.asdict(cell) | r | {"paper_table2": paper, "paper_table3": paper3}
            print(f"  final return {fmt(r['final_return_mean'], r['final_return_std'])}", flush=True)
            results_path.write_text(json.dumps({"protocol": protocol, "cells": results}, indent=1))
    except (ConfigError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    text = tables(results, protocol, args.horizons, args.noise)
    (out / "reproduce.md").write_text(text)
    plot(results, out / "fig3.png", base.env.noise_level)
    print(text)
    print(f"wrote {results_path}, {out / 'reproduce.md'}, {out / 'fig3.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
