"""Which method for which LQ problem: CE, soft LSPI, SB-RPG, PPO and REINFORCE against environment
steps, scored exactly, with RPG/IPO (model-based) as reference lines (issue 12).

Systems: the paper's (m = 1, n = 3) and seeded random ones, ``LQSystem.random(m, n, state_noise=2,
input_noise=2, additive=True)`` with (m, n) = (3, 2), (8, 4), (16, 8) (generator seed ``system_seed``;
multiplicative noise on state and input, additive noise; K = 0 admissible, ρ(γ𝓛_0) = 0.95²).
Every method starts from K = 0, Σ = 0.5·I and sees the system only through ``LQEnv`` rollouts
(RPG/IPO excepted: they use the exact model and no environment steps).

- CE (``torch_lq.trainers.ce.train_ce``) and soft LSPI (``torch_lq.trainers.lspi.train_lspi``): one
  run per budget and seed (a budget is spent in one collection round; their defaults).
- SB-RPG (``train_sbrpg`` defaults), PPO and REINFORCE (as in ``experiments/torchrl_agents.py``):
  one run per seed with the largest budget; the learning curve gives the error at smaller budgets.

Outputs in ``--out`` (default ``results/compare``): ``<system>.png`` (relative error
(f − f*)/|f*| against environment steps, medians and inter-quartile bands over seeds, log axes),
``compare.csv`` (system, method, seed, env_steps, rel_error, status, wall_s: one row per run and
budget / evaluation), ``compare.md`` (the median table with the failures counted, and wall times).
A run that raises a named error (e.g. ``IdentificationError``) is recorded with its error name and
an infinite error, never dropped.

    python experiments/compare_methods.py --quick     # seconds: smoke run (used by the tests)
    python experiments/compare_methods.py             # the committed results (budgets: see Args)
"""
from __future__ import annotations

import csv
import dataclasses
import importlib.util
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

from torch_lq import errors, exact
from torch_lq.evaluation import ExactEvaluator
from torch_lq.system import LQSystem
from torch_lq.trainers.ce import train_ce
from torch_lq.trainers.lspi import train_lspi
from torch_lq.trainers.rpg import train_ipo, train_rpg
from torch_lq.trainers.sbrpg import train_sbrpg

SYSTEMS = ("paper", "random3x2", "random8x4", "random16x8")
METHODS = ("CE", "LSPI", "SB-RPG", "PPO", "REINFORCE")
COLUMNS = ("system", "method", "seed", "env_steps", "rel_error", "status", "wall_s")
LIBRARY_ERRORS = tuple(getattr(errors, name) for name in errors.__all__)


@dataclass
class Args:
    """Settings of the comparison (every field is a command-line flag)."""

    out: str = "results/compare"
    """directory for the figures, compare.csv and compare.md"""
    systems: tuple[str, ...] = SYSTEMS
    """systems to run (paper, random3x2, random8x4, random16x8)"""
    methods: tuple[str, ...] = METHODS
    """model-free methods to run (CE, LSPI, SB-RPG, PPO, REINFORCE)"""
    seeds: int = 5
    """seeds per method (0, 1, ...)"""
    budgets: tuple[int, ...] = (10_000, 30_000, 100_000, 300_000, 1_000_000, 3_000_000, 10_000_000)
    """environment-step budgets of the table (CE and LSPI: one run each)"""
    large_budget_cap: int = 1_000_000
    """largest CE/LSPI budget on the 8×4 and 16×8 systems (memory: the transitions are kept)"""
    curve_budget: int = 1_024_000
    """environment steps of each SB-RPG, PPO and REINFORCE run (their curves give smaller budgets)"""
    eval_rollouts: int = 100
    """Monte Carlo trajectories of each PPO/REINFORCE evaluation (the exact columns are what is plotted)"""
    system_seed: int = 0
    """generator seed of the random systems"""
    threads: int = 1
    """torch.set_num_threads"""
    quick: bool = False
    """seconds-long smoke run: 2 seeds, two systems, tiny budgets"""

    def effective(self) -> "Args":
        if not self.quick:
            return self
        return dataclasses.replace(self, seeds=min(self.seeds, 2), systems=tuple(s for s in self.systems
                                                                                if s in ("paper", "random3x2")),
                                   budgets=(10_000, 30_000), curve_budget=65_536, eval_rollouts=20)


def make_system(name: str, seed: int) -> LQSystem:
    if name == "paper":
        return LQSystem.paper()
    if not name.startswith("random") or "x" not in name:
        raise ValueError(f"system must be one of {SYSTEMS}, got {name!r}")
    m, n = (int(v) for v in name[len("random"):].split("x"))
    return LQSystem.random(m, n, generator=torch.Generator().manual_seed(seed), state_noise=2, input_noise=2,
                           additive=True)


def _agents_module():
    path = Path(__file__).with_name("torchrl_agents.py")
    spec = importlib.util.spec_from_file_location("torchrl_agents", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module                    # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


# ------------------------------------------------------------------------------------------ runs
def budget_runs(method: str, system: LQSystem, name: str, budgets, seeds: int, optimum) -> list[dict]:
    """CE or LSPI: one run per (budget, seed); a named error is a row with its name and rel_error = inf."""
    trainer = train_ce if method == "CE" else train_lspi
    rows = []
    for budget in budgets:
        for seed in range(seeds):
            start = time.perf_counter()
            try:
                result = trainer(system, budget=budget, seed=seed, optimum=optimum)
                rel, status, steps = result.relative_error, "ok", result.env_steps
            except LIBRARY_ERRORS as err:
                rel, status, steps = math.inf, type(err).__name__, budget
            rows.append(dict(system=name, method=method, seed=seed, env_steps=steps, budget=budget, rel_error=rel,
                             status=status, wall_s=time.perf_counter() - start))
    return rows


def curve_runs(method: str, system: LQSystem, name: str, args: Args, optimum, agents) -> list[dict]:
    """SB-RPG, PPO or REINFORCE: one run of ``curve_budget`` steps per seed, one row per evaluation."""
    rows = []
    for seed in range(args.seeds):
        start = time.perf_counter()
        try:
            if method == "SB-RPG":
                history = train_sbrpg(system, budget=args.curve_budget, seed=seed, optimum=optimum).history
                curve = [(r["env_steps"], r["rel_error"]) for r in history]
            else:
                agent_args = agents.Args(total_frames=args.curve_budget, eval_rollouts=args.eval_rollouts)
                evaluator = ExactEvaluator(system, every=agent_args.eval_every, rollouts=args.eval_rollouts,
                                           seed=10_000 + seed, optimum=optimum)
                history = agents.train(method, system, agent_args, seed, evaluator, None, progress=False)
                curve = [(r["env_steps"], r["rel_gap"]) for r in history]
            status = "ok"
        except LIBRARY_ERRORS as err:
            curve, status = [(args.curve_budget, math.inf)], type(err).__name__
        wall = time.perf_counter() - start
        rows += [dict(system=name, method=method, seed=seed, env_steps=steps, budget=None, rel_error=rel,
                      status=status, wall_s=wall) for steps, rel in curve]
    return rows


def reference_errors(system: LQSystem, optimum) -> dict[str, float]:
    """The model-based methods' final relative errors: RPG (250 iterations, Armijo line search: the
    default fixed steps overshoot on the random systems) and IPO (10 iterations)."""
    return {"RPG": train_rpg(system, line_search=True, optimum=optimum).relative_error,
            "IPO": train_ipo(system, optimum=optimum).relative_error}


# ------------------------------------------------------------------------------------------ summaries
def at_budget(rows: list[dict], method: str, budget: int, seeds: int) -> list[float]:
    """Per seed: the error of the run with this budget (CE/LSPI) or the last evaluation within it."""
    values = []
    for seed in range(seeds):
        mine = [r for r in rows if r["method"] == method and r["seed"] == seed]
        if mine and mine[0]["budget"] is not None:
            values += [r["rel_error"] for r in mine if r["budget"] == budget]
        else:
            within = [r for r in mine if r["env_steps"] <= budget]
            if within and max(r["env_steps"] for r in mine) >= budget / 2:
                values.append(within[-1]["rel_error"])
    return values


def _cell(values: list[float], seeds: int) -> str:
    if not values:
        return "—"
    finite = [v for v in values if math.isfinite(v)]
    text = f"{np.median(values):.1e}" if len(finite) * 2 > len(values) else "diverged"
    return text + (f" ({len(values) - len(finite)}/{len(values)} failed)" if len(finite) < len(values) else "")


def write_table(path: Path, rows: list[dict], references: dict, args: Args, walls: dict) -> None:
    lines = ["| system | method | " + " | ".join(f"{b:.0e}" for b in args.budgets) + " | wall s |",
             "|---|---|" + "---|" * (len(args.budgets) + 1)]
    for name in args.systems:
        for method in args.methods:
            mine = [r for r in rows if r["system"] == name]
            cells = [_cell(at_budget(mine, method, b, args.seeds), args.seeds) for b in args.budgets]
            wall = f"{walls[name, method]:.0f}" if (name, method) in walls else "—"
            lines.append(f"| {name} | {method} | " + " | ".join(cells) + f" | {wall} |")
        for ref, value in references[name].items():
            lines.append(f"| {name} | {ref} (exact model, 0 steps) | " + " | ".join([f"{value:.1e}"] * len(args.budgets))
                         + " | — |")
    text = ("Median relative error (f(K, Σ) − f*)/|f*| over seeds (exact scoring) at each environment-step budget; "
            "'k/n failed' counts runs that raised a named error (IdentificationError: the estimate could not be "
            "used) or returned an inadmissible policy.\n\n" + "\n".join(lines) + "\n")
    path.write_text(text)


def write_csv(path: Path, rows: list[dict]) -> None:
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)


def plot(path: Path, name: str, rows: list[dict], references: dict, args: Args) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 5))
    for method in args.methods:
        mine = [r for r in rows if r["method"] == method]
        if not mine:
            continue
        if mine[0]["budget"] is not None:
            x = np.array(sorted({r["budget"] for r in mine}), dtype=float)
            ys = np.array([[r["rel_error"] for r in mine if r["budget"] == b] for b in x])
        else:
            x = np.array(sorted({r["env_steps"] for r in mine if r["env_steps"] > 0}), dtype=float)
            ys = np.array([at_budget(mine, method, b, args.seeds) or [math.nan] * args.seeds for b in x])
        ys = np.clip(np.where(np.isfinite(ys), ys, 1e3), 1e-16, 1e3)
        (line,) = ax.plot(x, np.median(ys, axis=1), marker="o" if method in ("CE", "LSPI") else None, label=method)
        ax.fill_between(x, np.quantile(ys, 0.25, axis=1), np.quantile(ys, 0.75, axis=1), color=line.get_color(),
                        alpha=0.2, linewidth=0)
    for ref, style in (("RPG", "--"), ("IPO", ":")):
        ax.axhline(max(references[ref], 1e-16), color="gray", linestyle=style, label=f"{ref} (exact model)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("relative error (f − f*)/|f*|")
    ax.set_title(f"{name}: median and inter-quartile band over {args.seeds} seeds (failures drawn at 1e3)",
                 fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> list[dict]:
    """Method-major: after every (method, system) the CSV, the figures and the table are rewritten
    from what has run, so an interrupted run leaves consistent partial results."""
    args = tyro.cli(Args, args=argv, description=__doc__.splitlines()[0]).effective()
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    agents = _agents_module() if {"PPO", "REINFORCE"} & set(args.methods) else None
    systems = {name: make_system(name, args.system_seed) for name in args.systems}
    optima = {name: exact.solve_riccati(system) for name, system in systems.items()}
    references = {name: reference_errors(system, optima[name]) for name, system in systems.items()}
    rows, walls = [], {}
    for method in args.methods:
        for name, system in systems.items():
            start = time.perf_counter()
            if method in ("CE", "LSPI"):
                cap = args.large_budget_cap if system.state_dim >= 8 else max(args.budgets)
                rows += budget_runs(method, system, name, [b for b in args.budgets if b <= cap], args.seeds,
                                    optima[name])
            else:
                rows += curve_runs(method, system, name, args, optima[name], agents)
            walls[name, method] = time.perf_counter() - start
            print(f"{name} {method}: {walls[name, method]:.1f} s", flush=True)
            write_csv(out / "compare.csv", rows)
            plot(out / f"{name}.png", name, [r for r in rows if r["system"] == name], references[name], args)
            write_table(out / "compare.md", rows, references, args, walls)
    print((out / "compare.md").read_text())
    return rows


if __name__ == "__main__":
    main()
