"""SB-RPG on the paper's system: relative cost error against environment steps (issue 5's benchmark).

For each configuration, ``--seeds`` runs of :func:`torch_lq.trainers.sbrpg.train_sbrpg` with a budget of
the largest checkpoint; the trainer's averaging and step sizes do not depend on the budget, so the
history row with the most environment steps ≤ a checkpoint is the state a run with that budget
ends in (``--check`` verifies this for one seed at 4·10⁶).  Configurations:

- ``two_point``: the library defaults (antithetic pairs on common random numbers, noise control
  variates, curvature-normalised steps, iterate averaging, cost test);
- ``two_point, no CV``: the same without the control variates;
- ``one_point``: the defaults with the paper's one-point estimator (r = 0.1, no control variates);
- ``paper``: the paper's Algorithm 1 as printed (``PAPER_SETTINGS``: one-point, the paper's Σ
  pull-back, constant steps, last iterate, no cost test).

Prints a markdown table: the median over seeds of the relative error |f − f*|/|f*| of the returned
(averaged) policy and of the last iterate at each checkpoint, and the median wall time to reach it
(one thread: ``torch.set_num_threads(1)``; the history rows' exact-cost evaluation is included).
Targets (two_point): ≤ 1e-2 at 2·10⁵, ≤ 1e-4 at 4·10⁶, the 4·10⁶ run in under 10 s.

    python benchmarks/bench_sbrpg.py [--seeds 10] [--checkpoints 2e5 1e6 4e6 1e7] [--configs ...] [--check]
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

from torch_lq import exact
from torch_lq.system import LQSystem
from torch_lq.trainers.sbrpg import PAPER_SETTINGS, train_sbrpg

CONFIGS = {
    "two_point": {},
    "two_point, no CV": dict(control_variates=False),
    "one_point": dict(estimator="one_point"),
    "paper": PAPER_SETTINGS,
}


def at_checkpoints(history: list[dict], checkpoints: list[float]) -> list[dict]:
    """The last row with env_steps ≤ c, for each checkpoint c."""
    return [[row for row in history if row["env_steps"] <= c][-1] for c in checkpoints]


def run(config: str, seeds: int, checkpoints: list[float], optimum) -> dict:
    system = LQSystem.paper()
    rows = []
    for seed in range(seeds):
        result = train_sbrpg(system, budget=int(max(checkpoints)), seed=seed, optimum=optimum, **CONFIGS[config])
        rows.append(at_checkpoints(result.history, checkpoints))
    median = lambda key, i: statistics.median(r[i][key] for r in rows)          # noqa: E731
    return {c: dict(rel=median("rel_error", i), last=median("iterate_rel_error", i), wall=median("wall_s", i),
                    worst=max(r[i]["rel_error"] for r in rows)) for i, c in enumerate(checkpoints)}


def check_budget_independence(optimum) -> None:
    """A 4·10⁶-step run ends where the 10⁷-step run's history says it does (seed 0)."""
    system = LQSystem.paper()
    start = time.perf_counter()
    short = train_sbrpg(system, budget=4_000_000, seed=0, optimum=optimum)
    wall = time.perf_counter() - start
    long = train_sbrpg(system, budget=10_000_000, seed=0, optimum=optimum)
    row = at_checkpoints(long.history, [4e6])[0]
    same = row["env_steps"] == short.env_steps and row["rel_error"] == short.relative_error
    print(f"budget 4e6 run: {short.env_steps} steps, rel error {short.relative_error:.3e}, wall {wall:.2f} s; "
          f"the 1e7 run's row at 4e6: {row['env_steps']} steps, {row['rel_error']:.3e} -> "
          f"{'identical' if same else 'DIFFERENT'}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--checkpoints", type=float, nargs="+", default=[2e5, 1e6, 4e6, 1e7])
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    parser.add_argument("--check", action="store_true", help="also verify a 4e6 budget ends at the 1e7 run's row")
    args = parser.parse_args()
    torch.set_num_threads(1)
    optimum = exact.solve_riccati(LQSystem.paper())
    checkpoints = sorted(args.checkpoints)
    header = " | ".join(f"{c:.0e} steps" for c in checkpoints)
    print(f"Paper's system, median over {args.seeds} seeds: relative error of the returned (averaged) policy "
          f"[last iterate] (wall s)\n")
    print(f"| configuration | {header} |\n|---|" + "---|" * len(checkpoints))
    results = {}
    for config in args.configs:
        results[config] = run(config, args.seeds, checkpoints, optimum)
        cells = " | ".join(f"{r['rel']:.1e} [{r['last']:.1e}] ({r['wall']:.1f} s)" for r in results[config].values())
        print(f"| {config} | {cells} |", flush=True)
    if "two_point" in results:
        r = results["two_point"]
        print()
        for steps, bound in [(2e5, 1e-2), (4e6, 1e-4)]:
            if steps in r:
                verdict = "PASS" if r[steps]["rel"] <= bound else "FAIL"
                print(f"two_point at {steps:.0e}: median {r[steps]['rel']:.2e} (worst seed {r[steps]['worst']:.2e}) "
                      f"<= {bound:g}: {verdict}")
        if 4e6 in r:
            print(f"two_point 4e6 wall: {r[4e6]['wall']:.2f} s < 10 s: {'PASS' if r[4e6]['wall'] < 10 else 'FAIL'}")
    if args.check:
        check_budget_independence(optimum)


if __name__ == "__main__":
    main()
