"""The acceptance matrix: every scenario on every law variant, each figure against its target.

Runs :mod:`piezowatch.models.sim.scenarios` (simulated actuators through the real
pipeline) and prints one row per scenario and figure, one column per variant (the
value, ``ok``/``FAIL`` against the target, ``-`` for a figure without one, ``n/a`` when
the estimators gave no value), then the CPU cost of each scenario and a summary line.
Variants are four letters, one per law (cv, loss, thermal, wear): ``a`` the simulator's
original form, ``b`` the other (``models/sim/laws.py``).

    python bench/scenarios.py [--variants all|corners|aaaa,abab] [--scenario NAME ...]
                              [--seeds N] [--soak] [--jobs N] [--json out.json]

``--from-json`` prints the tables of a saved run. ``--seeds N`` adds N randomised units per variant (seeds 0..N-1) after the nominal one
(``--seeds N --no-nominal`` runs only them); ``--soak`` the long forms (an hour of
healthy drive, sessions of a minute, loops over four of the unit's own time constants).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor

from rich.console import Console
from rich.table import Table

from piezowatch.models.sim.scenarios import ALL_VARIANTS, CORNERS, SCENARIOS, ScenarioResult, run_scenario


def _one(args: tuple[str, str, int | None, bool]) -> ScenarioResult:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    return run_scenario(*args)


def _cell(f) -> str:
    """The value to 3 digits and a verdict: ``ok``, ``X`` (missed), nothing (no target)."""
    if f.value is None:
        return "n/a X" if f.passed is not None else "-"
    mark = "" if f.passed is None else (" ok" if f.passed else " X")
    return f"{f.value:.3g}{mark}"


def matrix_table(results: list[ScenarioResult], variants: list[str]) -> Table:
    t = Table(title="scenario x variant x figure: the value, 'ok' when it meets the target, 'X' when not, "
                    "'n/a' when the estimators gave none", show_lines=False)
    for col in ("scenario", "seed", "figure", "target"):
        t.add_column(col, no_wrap=True)
    for v in variants:
        t.add_column(v, justify="right", no_wrap=True, min_width=11)
    keys = sorted({(r.scenario, r.seed) for r in results}, key=lambda k: (list(SCENARIOS).index(k[0]), str(k[1])))
    by = {(r.scenario, r.seed, r.variant): r for r in results}
    for scn, seed in keys:
        first = next(by[(scn, seed, v)] for v in variants if (scn, seed, v) in by)
        for f in first.figures:
            cells = []
            for v in variants:
                r = by.get((scn, seed, v))
                cells.append(_cell(r.figure(f.name)) if r else "")
            t.add_row(scn, "nom" if seed is None else str(seed), f.name, f.target or "-", *cells)
    return t


def cost_table(results: list[ScenarioResult]) -> Table:
    t = Table(title="cost per scenario run (CPU seconds of simulation and pipeline, this process)")
    for col in ("scenario", "runs", "cpu mean s", "cpu max s", "event s", "sampled s", "sampled per cpu s"):
        t.add_column(col, justify="right" if col != "scenario" else "left")
    for scn in SCENARIOS:
        rs = [r for r in results if r.scenario == scn]
        if not rs:
            continue
        cpu = [r.cpu_s for r in rs]
        t.add_row(scn, str(len(rs)), f"{sum(cpu) / len(cpu):.2f}", f"{max(cpu):.2f}", f"{rs[0].event_s:.0f}",
                  f"{rs[0].sampled_s:.0f}", f"{sum(r.sampled_s for r in rs) / max(sum(cpu), 1e-9):.0f}")
    return t


def summary(results: list[ScenarioResult], wall_s: float) -> str:
    figs = [f for r in results for f in r.figures if f.passed is not None]
    ok = sum(f.passed for f in figs)
    missing = sum(f.value is None for f in figs)
    runs_ok = sum(bool(r.passed) for r in results)
    return (f"summary: {len(results)} runs, {runs_ok} meet every target; {len(figs)} figures with a target: "
            f"{ok} pass, {len(figs) - ok} fail (of which {missing} not measured); "
            f"CPU {sum(r.cpu_s for r in results):.1f} s" + (f", wall {wall_s:.1f} s" if wall_s == wall_s else ""))


def print_tables(results: list[ScenarioResult], variants: list[str], wall_s: float) -> None:
    console = Console(width=140 + 14 * len(variants))
    console.print(matrix_table(results, variants))
    console.print(cost_table(results))
    print(summary(results, wall_s))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--variants", default="corners", help="all | corners | comma-separated codes (aaaa,abab)")
    ap.add_argument("--scenario", action="append", choices=list(SCENARIOS), help="repeatable; default all")
    ap.add_argument("--seeds", type=int, default=0, help="randomised units per variant (seeds 0..N-1)")
    ap.add_argument("--no-nominal", action="store_true", help="only the randomised units")
    ap.add_argument("--soak", action="store_true", help="the long forms of the scenarios")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes (the machine is shared: default 1)")
    ap.add_argument("--json", help="write every result here")
    ap.add_argument("--from-json", help="print the tables of a run saved with --json (no simulation)")
    args = ap.parse_args(argv)
    if args.from_json:
        with open(args.from_json) as fh:
            results = [ScenarioResult.from_dict(d) for d in json.load(fh)]
        variants = list(dict.fromkeys(r.variant for r in results))
        print_tables(results, variants, float("nan"))
        return 0
    variants = (list(ALL_VARIANTS) if args.variants == "all" else list(CORNERS) if args.variants == "corners"
                else [v.strip() for v in args.variants.split(",") if v.strip()])
    seeds: list[int | None] = ([] if args.no_nominal else [None]) + list(range(args.seeds))
    jobs = [(s, v, seed, args.soak) for s in (args.scenario or SCENARIOS) for seed in seeds for v in variants]
    w0 = time.perf_counter()
    results: list[ScenarioResult] = []
    if args.jobs > 1:
        with ProcessPoolExecutor(args.jobs) as ex:
            results = list(ex.map(_one, jobs))
    else:
        for j in jobs:
            results.append(_one(j))
            print(f"  {j[0]} {j[1]} seed={j[2]}: {results[-1].cpu_s:.2f} s", file=sys.stderr, flush=True)
    wall = time.perf_counter() - w0
    print_tables(results, variants, wall)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump([r.to_dict() for r in results], fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
