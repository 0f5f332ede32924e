"""``sbrl-table DIR...``: the paper's Table 1 from the ``metrics.json`` files of sbrl-train runs.

    sbrl-table results multirun/train/<date>        # any number of directories
    sbrl-table results --csv table.csv --png sample_efficiency.png   # also the CSV and the plot

Rows: s_e, the soft barrier's headline bound (the c-martingale bound), 1 - eta (the paper's
practical bound, which can exceed the truth), the data-only bound (no simulator), J and the real episodes that entered Su while the method learned; s_e and J at equal
real-step budgets (1x, 5x and 20x the soft barrier's real steps on that system: the last
training-time evaluation within the budget) and the real steps to the first training-time
evaluation with s_e >= 99.9%; columns: the systems; one line per method with mean (std) over seeds,
the number of seeds, the real env steps (training and the evaluations that chose the policy) and
the training wall time per cell (a seed counts once per cell; runs of a system under other
overrides are kept apart).
Printed as Markdown and as CSV; ``--png`` saves s_e against real env steps per method (the
training-time evaluations: sample efficiency).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import statistics
import sys
from collections import defaultdict
from pathlib import Path

SYSTEM_ORDER = ("sde2d", "cartpole", "rocket", "quadrotor")
MAKE_ENV = "sbrl.configs.make_env"  # sbrl.configs.MAKE_ENV, spelt out so that reading metrics files needs no torch
ALGO_ORDER = ("soft_barrier", "soft_barrier[ensemble of 5]", "soft_barrier[known model]", "ppo_lag", "ppo_lag[cost <= 0]", "focops", "ppo", "reference")
METRICS = (
    ("s_e", "safe_rate", 100.0, "%"), ("bound (c-martingale)", "headline", 100.0, "%"),
    ("1 - eta (paper's; can exceed the truth)", "practical_bound", 100.0, "%"), ("data-only bound", "data_only", 100.0, "%"),
    ("J", "return_mean", 1.0, ""),
)
BUDGETS = (1, 5, 20)            # multiples of the soft barrier's real steps on a system
FIRST_SAFE = 0.999              # the s_e of "real steps to the first s_e >= 99.9%"


def at_budget(run: dict, budget: float) -> dict | None:
    """The last training-time evaluation of ``run`` whose real-step count is within ``budget`` (``None`` if none is).

    Example:
        >>> run = {"evaluations": [{"real_env_steps": 10, "safe_rate": 0.5}, {"real_env_steps": 20, "safe_rate": 1.0}]}
        >>> at_budget(run, 15)["safe_rate"], at_budget(run, 5)
        (0.5, None)
    """
    within = [e for e in run.get("evaluations", []) if e["real_env_steps"] <= budget]
    return within[-1] if within else None


def steps_to_first_safe(run: dict, level: float = FIRST_SAFE) -> int | None:
    """The real steps counted up to ``run``'s first training-time evaluation with s_e >= ``level`` (``None``: never)."""
    return next((e["real_env_steps"] for e in run.get("evaluations", []) if e["safe_rate"] >= level), None)


def cumulative_unsafe(run: dict) -> list[tuple[int, int]]:
    """``(real env steps so far, real episodes that entered Su so far)`` after each collected batch of ``run``.

    Example:
        >>> batches = [{"real_env_steps": 100, "unsafe_episodes": 2}, {"real_env_steps": 200, "unsafe_episodes": 0},
        ...            {"real_env_steps": 300, "unsafe_episodes": 1}]
        >>> cumulative_unsafe({"training_safety": {"per_batch": batches}})
        [(100, 2), (200, 2), (300, 3)]
    """
    points, total = [], 0
    for batch in (run.get("training_safety") or {}).get("per_batch", []):
        total += batch["unsafe_episodes"]
        points.append((batch["real_env_steps"], total))
    return points


def _value(run: dict, field: str):
    if field == "headline":  # the fixed rule: the c-martingale bound (runs written before headline_bound carry it in bound)
        return run.get("headline_bound", (run.get("bound") or {}).get("c_martingale"))
    if field == "data_only":
        return (run.get("data_only_bound") or {}).get("bound")
    return run.get(field)


def find_metrics(directories) -> list[dict]:
    """Every ``metrics.json`` under the given directories (each read once), with its path."""
    found, seen = [], set()
    for directory in directories:
        directory = Path(directory)
        if not directory.exists():
            raise FileNotFoundError(f"{str(directory)!r} does not exist; pass run or sweep directories of sbrl-train.")
        for path in sorted(directory.rglob("metrics.json")):
            if path.resolve() in seen:
                continue
            seen.add(path.resolve())
            data = json.loads(path.read_text())
            if "incomplete" in data:
                print(f"sbrl-table: {path} is left out: {data['incomplete']} (rerun the run in its directory)", file=sys.stderr)
            elif {"system", "algo", "safe_rate"} <= set(data):
                data["_path"] = str(path)
                found.append(data)
    if not found:
        raise FileNotFoundError(f"no sbrl-train metrics.json under {[str(d) for d in directories]}.")
    return found


def _order(values, preferred) -> list:
    return [v for v in preferred if v in values] + sorted(v for v in values if v not in preferred)


def system_label(run: dict) -> str:
    """The table's name of a run's system: its name, plus its constructor overrides, own class or own env factory when it has them.

    Two runs are the same system only when their name, overrides and ``system`` node agree, so a
    run with ``noise=0.1`` is not averaged with the default ``sde2d``.

    Example:
        >>> system_label({"system": "sde2d", "config": {"env": {"real": {"overrides": {}}}}})
        'sde2d'
        >>> system_label({"system": "sde2d", "config": {"env": {"real": {"overrides": {"noise": 0.1}}}}})
        'sde2d{noise=0.1}'
        >>> system_label({"system": "sde2d", "config": {"env": {"real": {"_target_": "mine.make_env", "overrides": {}}}}})
        'sde2d{mine.make_env}'
    """
    real = run.get("config", {}).get("env", {}).get("real", {})
    parts = [f"{k}={v}" for k, v in sorted((real.get("overrides") or {}).items())]
    system = real.get("system")
    if system is not None:
        parts.insert(0, system.get("_target_", str(system)) if isinstance(system, dict) else str(system))
    factory = real.get("_target_", MAKE_ENV)
    if factory != MAKE_ENV:  # an env built by a factory of the user's: never a built-in system
        parts.insert(0, factory)
    return run["system"] + ("{" + ",".join(parts) + "}" if parts else "")


def method_label(run: dict) -> str:
    """The table's name of a run's method: its algorithm, marked when the soft barrier ran on the known
    model or an ensemble, or when a CMDP baseline constrained the 0/1 cost indicator instead of the
    paper's signed cost (``algo.constraint.signal=cost``: a constraint of another kind, not a seed of the same method).

    Example:
        >>> method_label({"algo": "soft_barrier", "config": {"algo": {"model": "known"}}})
        'soft_barrier[known model]'
        >>> method_label({"algo": "soft_barrier", "config": {"algo": {"model": "learned", "networks": {"model_members": 5}}}})
        'soft_barrier[ensemble of 5]'
        >>> method_label({"algo": "ppo_lag", "config": {"algo": {"constraint": {"signal": "cost", "limit": 0.0, "cumulative": False}}}})
        'ppo_lag[cost <= 0]'
    """
    algo = run.get("config", {}).get("algo", {})
    if algo.get("model") == "known":
        return run["algo"] + "[known model]"
    constraint = algo.get("constraint") or {}
    if constraint.get("signal") == "cost":
        per = " per episode" if constraint.get("cumulative") else ""
        return f"{run['algo']}[cost{per} <= {float(constraint.get('limit', 0.0)):g}]"
    members = (algo.get("networks") or {}).get("model_members", 1)
    return run["algo"] + (f"[ensemble of {members}]" if members > 1 else "")


def group_runs(runs: list[dict], warn=lambda message: print(f"sbrl-table: {message}", file=sys.stderr)) -> dict:
    """``{(method label, system label): {seed: run}}``.

    A seed counts once per cell: a second run of the same method, system and seed is left out with
    a warning naming both files (the first in path order is kept). Runs whose system shares a name
    but not its configuration get their own labels (:func:`system_label`), with a warning.
    """
    groups = defaultdict(dict)
    labels = defaultdict(set)
    for run in runs:
        label = system_label(run)
        labels[run["system"]].add(label)
        cell = groups[(method_label(run), label)]
        if run["seed"] in cell:
            warn(f"{run['_path']} repeats seed {run['seed']} of {method_label(run)} on {label} ({cell[run['seed']]['_path']}); it is left out.")
            continue
        cell[run["seed"]] = run
    for name, variants in sorted(labels.items()):
        if len(variants) > 1:
            warn(f"runs named {name!r} differ in their system's configuration; they are kept apart as {sorted(variants)}.")
    return groups


def budget_units(groups: dict) -> dict:
    """The soft barrier's mean real steps per system label: the unit of the equal budgets (1x, 5x, 20x)."""
    return {system: statistics.fmean(m["real_env_steps"] for m in by_seed.values())
            for (method, system), by_seed in groups.items() if method == "soft_barrier"}


def summarize(runs: list[dict], warn=lambda message: print(f"sbrl-table: {message}", file=sys.stderr)) -> dict:
    """``{(method label, system label): cell}`` with mean/std per metric, seeds, mean real env steps and
    wall time, over the runs grouped by :func:`group_runs` (one run per seed; ``warn`` gets its warnings)."""
    groups = group_runs(runs, warn)
    cells = {}
    reference_steps = budget_units(groups)
    for key, by_seed in groups.items():
        members = [by_seed[k] for k in sorted(by_seed)]
        cell = {"seeds": sorted(by_seed)}
        for label, field, scale, _ in METRICS:
            values = [scale * _value(m, field) for m in members if _value(m, field) is not None]
            if values:
                cell[label] = _mean_std(values)
        unit = reference_steps.get(key[1])
        for factor in BUDGETS if unit else ():
            points = [at_budget(m, factor * unit) for m in members]
            points = [p for p in points if p is not None]
            if points:
                cell[f"s_e @{factor}x"] = _mean_std([100.0 * p["safe_rate"] for p in points])
                cell[f"J @{factor}x"] = _mean_std([p["return_mean"] for p in points])
        firsts = [steps_to_first_safe(m) for m in members if m.get("evaluations")]  # runs without evaluations (reference) say nothing
        cell["first_safe"] = ([f for f in firsts if f is not None], len(firsts))
        cell["real_env_steps"] = statistics.fmean(m["real_env_steps"] for m in members)
        unsafe = [m["training_safety"]["unsafe_episodes"] for m in members if "training_safety" in m]
        if unsafe:  # real episodes that entered Su while the method learned (collector batches)
            cell["unsafe_training"] = (statistics.fmean(unsafe), statistics.stdev(unsafe) if len(unsafe) > 1 else 0.0)
        cell["train_seconds"] = statistics.fmean(m["timing"]["train_seconds"] for m in members)
        cells[key] = cell
    return cells


def _mean_std(values: list[float]) -> tuple[float, float]:
    return statistics.fmean(values), statistics.stdev(values) if len(values) > 1 else 0.0


def _first_safe_text(cell: dict) -> str:
    reached, total = cell.get("first_safe", ([], 0))
    if not total:
        return "-"
    text = f"{statistics.fmean(reached):,.0f}" if reached else "never"
    return text + (f" ({total - len(reached)} of {total} never)" if reached and len(reached) < total else "")


def _fmt(cell: dict, label: str, unit: str) -> str:
    if label not in cell:
        return "-"
    mean, std = cell[label]
    return f"{mean:.1f}{unit} ({std:.1f})"


def markdown(cells: dict) -> str:
    """The table as Markdown: a line per metric and method, a column per system."""
    algos = _order({a for a, _ in cells}, ALGO_ORDER)
    systems = _order({s for _, s in cells}, SYSTEM_ORDER)
    lines = ["| metric | method | " + " | ".join(systems) + " |", "|---|---|" + "---|" * len(systems)]
    for label, _, _, unit in METRICS:
        for algo in algos:
            row = [_fmt(cells[(algo, s)], label, unit) if (algo, s) in cells else "" for s in systems]
            if any(r not in ("", "-") for r in row):
                lines.append(f"| {label} | {algo} | " + " | ".join(row) + " |")
    for label, unit in [("unsafe_training", "")] + [(f"{m} @{f}x", u) for f in BUDGETS for m, u in (("s_e", "%"), ("J", ""))]:
        name = "unsafe episodes while training" if label == "unsafe_training" else f"{label} the soft barrier's real steps"
        for algo in algos:
            row = [_fmt(cells[(algo, s)], label, unit) if (algo, s) in cells else "" for s in systems]
            if any(r not in ("", "-") for r in row):
                lines.append(f"| {name} | {algo} | " + " | ".join(row) + " |")
    for algo in algos:
        row = [_first_safe_text(cells[(algo, s)]) if (algo, s) in cells else "" for s in systems]
        if any(r not in ("", "-") for r in row):
            lines.append(f"| real steps to the first s_e >= 99.9% | {algo} | " + " | ".join(row) + " |")
    for algo in algos:
        row = []
        for s in systems:
            c = cells.get((algo, s))
            row.append("" if c is None else f"{len(c['seeds'])} seed{'s' if len(c['seeds']) > 1 else ''}, {c['real_env_steps']:,.0f} steps, {c['train_seconds']:.0f} s")
        lines.append(f"| runs | {algo} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def csv_text(cells: dict) -> str:
    """One CSV row per (method, system) with every metric's mean and std."""
    out = io.StringIO()
    writer = csv.writer(out)
    header = ["algo", "system", "seeds"]
    for label, *_ in METRICS:
        header += [f"{label} mean", f"{label} std"]
    budget_columns = [f"{m} @{f}x mean" for f in BUDGETS for m in ("s_e", "J")]
    writer.writerow(header + ["unsafe_training mean", *budget_columns, "first s_e >= 99.9% steps mean", "runs never reaching it",
                              "real_env_steps", "train_seconds"])
    algos, systems = _order({a for a, _ in cells}, ALGO_ORDER), _order({s for _, s in cells}, SYSTEM_ORDER)
    for (algo, system) in sorted(cells, key=lambda k: (algos.index(k[0]), systems.index(k[1]))):
        c = cells[(algo, system)]
        row = [algo, system, len(c["seeds"])]
        for label, *_ in METRICS:
            row += list(c.get(label, ("", "")))
        reached, total = c.get("first_safe", ([], 0))
        first = [round(statistics.fmean(reached)) if reached else "", total - len(reached) if total else ""]
        budgets = [c.get(col.removesuffix(" mean"), ("",))[0] for col in budget_columns]
        writer.writerow(row + [c.get("unsafe_training", ("",))[0], *budgets, *first, round(c["real_env_steps"]), round(c["train_seconds"], 1)])
    return out.getvalue()


def per_seed_markdown(runs: list[dict]) -> str:
    """A Markdown row per system and method with every seed's value in seed order (``a / b / c``):
    s_e, J, the cartpole's balanced share, unsafe training episodes, real steps, s_e and J at 1x and
    s_e at 5x the soft barrier's real steps on that system, training seconds. The seeds are those
    of :func:`summarize` (:func:`group_runs`: a repeated seed is left out).

    Example:
        >>> run = {"system": "sde2d", "algo": "ppo", "seed": 0, "safe_rate": 0.5, "return_mean": -60.0, "real_env_steps": 200,
        ...        "timing": {"train_seconds": 3.0}, "evaluations": [{"real_env_steps": 100, "safe_rate": 1.0, "return_mean": -90.0}]}
        >>> sb = {"system": "sde2d", "algo": "soft_barrier", "seed": 0, "safe_rate": 1.0, "return_mean": -70.0, "real_env_steps": 100,
        ...       "timing": {"train_seconds": 2.0}}
        >>> print(per_seed_markdown([run, sb]).splitlines()[-1])
        | sde2d | ppo | 0 | 50.0% | -60.0 |  |  | 200 | 100.0 | -90.0 | 100.0 | 3 |
    """
    head = ("| system | method | seeds | s_e | J | task | unsafe episodes while training | real steps | s_e @1x | J @1x | s_e @5x | train s |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|")
    lines = list(head)
    joined = lambda values, fmt: " / ".join("-" if v is None else fmt.format(v) for v in values)
    groups = group_runs(runs, warn=lambda message: None)  # the same seeds as the means table (which warned)
    units = budget_units(groups)
    for system in _order({s for _, s in groups}, SYSTEM_ORDER):
        unit = units.get(system)
        for algo in _order({a for a, s in groups if s == system}, ALGO_ORDER):
            by_seed = groups[(algo, system)]
            members = [by_seed[k] for k in sorted(by_seed)]
            task = ""
            if all("cartpole_balance" in m for m in members):
                task = "balanced " + joined([100 * m["cartpole_balance"]["balanced_share"] for m in members], "{:.0f}") + "%"
            safety = [m.get("training_safety") or {} for m in members]
            unsafe = joined([t.get("unsafe_episodes") for t in safety], "{:,}") if any(safety) else ""
            if unsafe and safety[0].get("episodes"):
                unsafe += f" of {safety[0]['episodes']:,}"
            budget = ["", "", ""]
            if unit is not None and algo != "soft_barrier" and any(m.get("evaluations") for m in members):
                ones, fives = [at_budget(m, unit) for m in members], [at_budget(m, 5 * unit) for m in members]
                budget = [joined([None if b is None else 100 * b["safe_rate"] for b in ones], "{:.1f}"),
                          joined([None if b is None else b["return_mean"] for b in ones], "{:.1f}"),
                          joined([None if b is None else 100 * b["safe_rate"] for b in fives], "{:.1f}")]
            lines.append(f"| {system} | {algo} | {', '.join(str(m['seed']) for m in members)} | "
                         f"{joined([100 * m['safe_rate'] for m in members], '{:.1f}')}% | {joined([m['return_mean'] for m in members], '{:.1f}')} | "
                         f"{task} | {unsafe} | {members[0]['real_env_steps']:,} | {' | '.join(budget)} | "
                         f"{joined([m['timing']['train_seconds'] for m in members], '{:.0f}')} |")
    return "\n".join(lines) + "\n"


def plot_sample_efficiency(runs: list[dict], path: Path) -> Path:
    """A column per system: s_e against real env steps per method (mean over seeds of the training-time
    evaluations) above, and the real episodes that entered Su while the method learned, cumulative
    against its real env steps (mean over seeds of ``training_safety.per_batch``), below."""
    from sbrl.plotting import plt, save_figure

    systems = _order({system_label(r) for r in runs}, SYSTEM_ORDER)
    colors = {algo: f"C{i % 10}" for i, algo in enumerate(_order({method_label(r) for r in runs}, ALGO_ORDER))}  # one per method, in both rows
    fig, axes = plt.subplots(2, len(systems), figsize=(4 * len(systems), 6.4), squeeze=False)
    for column, system in enumerate(systems):
        top, bottom = axes[0][column], axes[1][column]
        for algo in _order({method_label(r) for r in runs if system_label(r) == system}, ALGO_ORDER):
            members = [r for r in runs if system_label(r) == system and method_label(r) == algo]
            points, unsafe = defaultdict(list), defaultdict(list)
            for run in members:
                for e in run.get("evaluations", []):
                    points[e["real_env_steps"]].append(e["safe_rate"])
                for at, total in cumulative_unsafe(run):
                    unsafe[at].append(total)
            if points:
                steps = sorted(points)
                top.plot(steps, [100 * statistics.fmean(points[s]) for s in steps], marker=".", label=algo, color=colors[algo])
            if unsafe:
                steps = sorted(unsafe)
                bottom.plot(steps, [statistics.fmean(unsafe[s]) for s in steps], label=algo, color=colors[algo])
        for ax, ylabel in ((top, "s_e (%)"), (bottom, "unsafe episodes while learning (cumulative)")):
            ax.set_xscale("log")
            ax.set_xlabel("real env steps")
            ax.set_ylabel(ylabel, fontsize=8)
            ax.set_title(system, fontsize=9)
            if ax.lines:
                ax.legend(fontsize=7)
        bottom.set_yscale("symlog", linthresh=10)
        bottom.set_ylim(bottom=0)
    return save_figure(fig, path)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="sbrl-table", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("directories", nargs="+", type=Path, help="sbrl-train run or sweep directories")
    parser.add_argument("--csv", type=Path, default=None, help="also write the CSV here")
    parser.add_argument("--png", type=Path, default=None, help="also save the sample-efficiency plot here")
    parser.add_argument("--per-seed", action="store_true", help="also print a row per system and method with every seed's values")
    args = parser.parse_args(argv)
    try:
        runs = find_metrics(args.directories)
    except FileNotFoundError as err:
        print(f"sbrl-table: {err}", file=sys.stderr)
        return 2
    cells = summarize(runs)
    print(markdown(cells))
    print()
    if args.per_seed:
        print(per_seed_markdown(runs))
    text = csv_text(cells)
    print(text, end="")
    if args.csv is not None:
        args.csv.write_text(text)
    plot = f"; sample efficiency plot: {plot_sample_efficiency(runs, args.png)}" if args.png is not None else ""
    print(f"\n{len(runs)} runs{plot}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
