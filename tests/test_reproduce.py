"""The reproduction driver (experiments/reproduce.py): one tiny Table II cell on the CPU end to end."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import reproduce  # noqa: E402
import solver_ab  # noqa: E402

from .conftest import fast_compile_env  # noqa: E402

TINY = ["--preset", "cpu", "--robots", "4", "--iterations", "2", "--seeds", "2", "--log-every", "1"]


def test_reproduce_writes_the_tables_and_curves_and_reuses_finished_cells(tmp_path):
    args = TINY + ["--what", "table2", "--variants", "nlm", "--horizons", "1", "--out", str(tmp_path)]
    # The training in a child process, whose programs (two iterations of four robots) compile unoptimized
    script = Path(reproduce.__file__)
    res = subprocess.run(
        [sys.executable, str(script), *args], capture_output=True, text=True, timeout=900, env=fast_compile_env()
    )
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads((tmp_path / "reproduce.json").read_text())
    p = out["protocol"]
    assert (p["kind"], p["robots"], p["iterations"], p["seeds"], p["steps"]) == ("reduced", 4, 2, 2, 24)
    cell = out["cells"]["nlm_h1_low"]
    assert cell["paper_table2"] == [9.52, 0.38] and cell["iterations_done"] == 2
    assert len(cell["final_return_per_seed"]) == 2 and cell["curve_iterations"] == [1, 2]
    assert (
        "| nlm | " in (tmp_path / "reproduce.md").read_text()
        and "9.52 ± 0.38" in (tmp_path / "reproduce.md").read_text()
    )
    assert (tmp_path / "fig3.png").stat().st_size > 1000
    summary = tmp_path / "cells" / "nlm_h1_low" / "summary.json"
    stamp = summary.stat().st_mtime_ns
    assert reproduce.main(args) == 0  # an interrupted driver picks up: the finished cell is not retrained
    assert summary.stat().st_mtime_ns == stamp
    assert json.loads((tmp_path / "reproduce.json").read_text())["cells"]["nlm_h1_low"] == cell
    # A cell short of the protocol's iterations (here run at 2 of 3) continues with --resume, its curve kept,
    # and its wall clock counts both runs; without --resume it is reused as it is.
    more = list(args)
    more[more.index("--iterations") + 1] = "3"
    assert reproduce.main(more) == 0 and summary.stat().st_mtime_ns == stamp
    cmd = [sys.executable, str(script), *more, "--resume"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=fast_compile_env())
    assert res.returncode == 0 and "resuming at iteration 2 of 3" in res.stdout, res.stderr[-2000:]
    grown = json.loads((tmp_path / "reproduce.json").read_text())["cells"]["nlm_h1_low"]
    assert grown["iterations_done"] == 3 and grown["curve_iterations"] == [1, 2, 3]
    assert grown["curve_return_per_seed"][:2] == cell["curve_return_per_seed"]
    s = json.loads(summary.read_text())
    assert s["wall_clock_s"] == cell["wall_clock_s"] + s["wall_clock_s_this_run"]


def test_reproduce_refuses_bad_arguments_before_any_cell_runs(tmp_path, capsys):
    for bad in (["--horizons", "0"], ["--robots", "0"], ["--seeds", "0"]):
        assert reproduce.main(TINY + bad + ["--out", str(tmp_path / "r")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error:"), err
    assert not (tmp_path / "r").exists()


def test_table2_shows_himloco_in_its_h1_column_when_only_other_horizons_are_asked():
    # The first slice: --variants himloco nlm --horizons 5. HIMLoco trains its one cell, H = 1.
    protocol = dict(robots=64, iterations=150, steps=24, seeds=3, kind="reduced", preset="cpu", device="cpu")
    protocol |= {"return_metric": "episode/mean_return", "table2_noise": "low"}

    def cell(variant, horizon, mean, std):
        return {
            "variant": variant,
            "horizon": horizon,
            "noise": "low",
            "final_return_mean": mean,
            "final_return_std": std,
        }

    results = {"himloco_h1_low": cell("himloco", 1, -2.3, 0.48), "nlm_h5_low": cell("nlm", 5, -3.15, 2.84)}
    rows = reproduce.tables(results, protocol, [5], ["low"]).splitlines()
    assert "| model | H = 1 | H = 5 |" in rows
    assert "| himloco | -2.30 ± 0.48 / 8.59 ± 0.30 | not run / not in the paper |" in rows
    assert "| nlm | not run / 9.52 ± 0.38 | -3.15 ± 2.84 / 9.69 ± 0.28 |" in rows


def test_table2_names_cut_cells_and_compares_them_at_equal_iterations():
    # A per-cell time limit ended HIMLoco at 30 iterations and NLM at 20 of the protocol's 40.
    protocol = dict(robots=1024, iterations=40, steps=100, seeds=2, kind="reduced", preset="paper", device="gpu")
    protocol |= {"return_metric": "episode/mean_return", "table2_noise": "medium"}

    def cell(variant, horizon, curve):
        last = [x for x in curve[-1] if x is not None]
        return {
            "variant": variant,
            "horizon": horizon,
            "noise": "medium",
            "iterations_done": 10 * len(curve),
            "final_return_mean": sum(last) / len(last),
            "final_return_std": 0.0 if len(last) == 1 else abs(last[0] - last[1]) / 2,
            "curve_iterations": [10 * (i + 1) for i in range(len(curve))],
            "curve_return_per_seed": curve,
        }

    results = {
        "himloco_h1_medium": cell("himloco", 1, [[-5.0, -7.0], [1.0, 3.0], [4.0, 6.0]]),
        "nlm_h5_medium": cell("nlm", 5, [[-4.0, -6.0], [None, 2.5]]),
    }
    text = reproduce.tables(results, protocol, [5], ["medium"])
    rows = text.splitlines()
    assert "| himloco | 5.00 ± 1.00 (30 it) / 8.59 ± 0.30 | not run / not in the paper |" in rows
    assert "| nlm | not run / 9.52 ± 0.38 | 2.50 ± 0.00 (20 it) / 9.69 ± 0.28 |" in rows
    at = rows.index("Table II at iteration 20, the fewest any cell reached (the same samples per cell)")
    # HIMLoco's chunk at iteration 20 (seeds 1.0 and 3.0); NLM's seed whose episodes ended (2.5).
    assert rows[at + 4] == "| himloco | 2.00 ± 1.00 / 8.59 ± 0.30 | not run / not in the paper |"
    assert rows[at + 5] == "| nlm | not run / 9.52 ± 0.38 | 2.50 ± 0.00 / 9.69 ± 0.28 |"
    # Cells that all ran the protocol's iterations get neither the mark nor the second table.
    full = {k: r | {"iterations_done": 40} for k, r in results.items()}
    assert "Table II at iteration" not in reproduce.tables(full, protocol, [5], ["medium"])
    assert " it)" not in reproduce.tables(full, protocol, [5], ["medium"])


def test_solver_ab_tabulates_each_run_with_its_evaluations(tmp_path):
    def chunk(it, ret, level, fell):
        return {"iteration": it, "episode/mean_return": ret, "terrain_level": level, "episode/mean_fall": fell}

    def block(lin, its):
        return {"lin_rmse": lin, "yaw_rmse": 0.1, "trunk_rate_rms": 0.5, "fall_rate": 0.25, "solver_iterations": its}

    (tmp_path / "full_history.json").write_text(json.dumps([chunk(10, -1.0, 0.5, 0.9), chunk(20, 2.0, 0.25, 0.5)]))
    (tmp_path / "full_summary.json").write_text(json.dumps({"steps_per_second_median": 1234.0}))
    (tmp_path / "eval_full.json").write_text(json.dumps({"mjx": block(0.15, 4), "sim2sim": block(0.125, 100)}))
    (tmp_path / "it1_history.json").write_text(json.dumps([chunk(10, -2.0, 0.0, 1.0)]))
    (tmp_path / "eval_it1.json").write_text(json.dumps({"mjx": block(0.3, 1)}))
    (tmp_path / "eval_it1_mjx4.json").write_text(json.dumps({"mjx": block(0.25, 4)}))
    rows = solver_ab.table(solver_ab.load(tmp_path)).splitlines()
    # The last chunk's figures; a run trained with 4 iterations shows its own solve in the 4-iteration column.
    assert rows[2] == (
        "| full | 4 | 20 | 1,234 | 2.00 | 0.25 | 0.50 | 0.150 / 0.100 / 0.500 / 25.0 % |"
        " 0.150 / 0.100 / 0.500 / 25.0 % | 0.125 / 0.100 / 0.500 / 25.0 % |"
    )
    assert rows[3].startswith("| it1 | 1 | 10 | 0 | -2.00 | 0.00 | 1.00 | 0.300 / ")
    assert "| 0.250 / 0.100 / 0.500 / 25.0 % |  |" in rows[3]
    solver_ab.plot(solver_ab.load(tmp_path), tmp_path / "curves.png")
    assert (tmp_path / "curves.png").stat().st_size > 0
