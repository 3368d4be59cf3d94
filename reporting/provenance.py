"""What the report is made of: the provenance table at its top (runs folder as given, runs, seeds, data
files by name, budgets, hardware) and the list of runs at its end."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

from .runs import Run, count, is_minari, run_benchmark, run_budget

BENCHMARK_NAMES = {"d4rl": "D4RL", "robomimic": "robomimic", "minari": "Minari", None: "other"}


def seeds_text(runs: list[Run]) -> str:
    """ "0, 1, 2", or, where the methods ran different seeds, "BC 0, 1, 2; DT 0, 1"."""
    seeds = {a: sorted({r.seed for r in runs if r.algo == a}) for a in dict.fromkeys(r.algo for r in runs)}
    if len({tuple(s) for s in seeds.values()}) == 1:
        return ", ".join(map(str, next(iter(seeds.values()))))
    return "; ".join(f"{a.upper()} {', '.join(map(str, s))}" for a, s in seeds.items())


def evaluation_text(config: dict) -> Optional[str]:
    """How a run was evaluated, from its config: "10 episodes an evaluation, 20 at the end"."""
    if "eval_episodes" not in config:
        return None
    final = config.get("final_eval_episodes", config["eval_episodes"])
    return f"{config['eval_episodes']} episodes an evaluation, {final} at the end"


def data_label(dataset_arg: str) -> str:
    """A run's --dataset as a published page shows it: a registered name or Minari id as given, a file by its
    name only (its folder is the machine's that made the runs)."""
    if is_minari(dataset_arg) or not (dataset_arg.endswith((".hdf5", ".h5")) or "/" in dataset_arg):
        return dataset_arg
    return Path(dataset_arg).name


def provenance_markdown(runs_arg: str, runs: list[Run], ablation_runs: list[Run], algos) -> str:
    """The table at the top of the report: which runs it is made of (the runs folder as given on the
    command line), their seeds, data files (by name), budgets and hardware, all read from the runs'
    config.json, so a page of results needs no hand-written label. A budget is as the runs ran it,
    gradient steps × batch (× K), with their evaluation episodes and, for DT, the precision it resolved to."""
    every = runs + ablation_runs
    finished = sum(r.finished for r in runs)
    rows = [("runs folder", f"`{runs_arg}`")]
    count_text = f"{len(runs)} in the paper's setting ({finished} finished, {len(runs) - finished} unfinished)"
    if ablation_runs:
        count_text += f"; {len(ablation_runs)} of ablation settings"
    rows.append(("runs", count_text))
    rows.append(("seeds", seeds_text(every) if every else "—"))
    by_benchmark = {}  # "d4rl", ..., None for a dataset of no benchmark -> the --dataset arguments
    for r in every:
        by_benchmark.setdefault(run_benchmark(r.config, r.dataset), set()).add(
            data_label(str(r.config.get("dataset", r.dataset)))
        )
    for bench in sorted(by_benchmark, key=lambda b: (b not in BENCHMARK_NAMES, str(b))):
        files = ", ".join(f"`{d}`" for d in sorted(by_benchmark[bench]))
        rows.append((f"data, {BENCHMARK_NAMES.get(bench, bench)}", files))
    for a in [a for a in dict.fromkeys([*algos, *sorted({r.algo for r in every})]) if any(r.algo == a for r in every)]:
        mine = [r for r in every if r.algo == a]
        budgets = {  # (steps, batch, K) -> as written; K for the methods that have one (DT, FDT), even K = 1
            b[:3]: f"{b[0]:,} steps × {b[1]:,}" + (f" × K {b[2]}" if r.config.get("context_len") is not None else "")
            for r in mine
            if (b := run_budget(r))
        }
        evaluations = sorted({e for r in mine if (e := evaluation_text(r.config))})
        precisions = sorted({r.config["precision"] for r in mine if "precision" in r.config})  # DT's, auto resolved
        parts = [
            " or ".join(text for _, text in sorted(budgets.items())) or "steps and batch not recorded",
            " or ".join(evaluations) or "evaluation episodes not recorded",
            *([" or ".join(precisions)] if precisions else []),
        ]
        rows.append((f"budget, {a.upper()}", "; ".join(parts)))
    hardware = {}
    for r in every:
        hardware.setdefault(r.config.get("hardware"), []).append(r)
    if set(hardware) <= {None}:
        hardware_text = "not recorded"
    elif len(hardware) == 1:
        hardware_text = str(next(iter(hardware)))
    else:
        hardware_text = "; ".join(
            f"{'not recorded' if h is None else h} ({count(len(rs), 'run')})"
            for h, rs in sorted(hardware.items(), key=lambda kv: (kv[0] is None, str(kv[0])))
        )
    rows.append(("hardware", hardware_text))
    lines = ["| Provenance | |", "|---|---|"]
    for key, value in rows:
        cell = str(value).replace("|", "\\|")  # a | inside a cell would end it
        lines.append(f"| {key} | {cell} |")
    return "\n".join(lines)


def status_markdown(runs, warnings, notes) -> str:
    lines = []
    for a, d in sorted({(r.algo, r.dataset) for r in runs}):
        mine = [r for r in runs if r.algo == a and r.dataset == d]
        done = [r.seed for r in mine if r.finished]
        partial = [
            f"{r.seed} (epoch {int(r.evals['epoch'][-1]) if 'epoch' in r.evals else 0}/{r.config.get('epochs', '?')})"
            for r in mine
            if not r.finished
        ]
        lines.append(
            f"- {a.upper()} `{d}`: finished seeds {done or '—'}"
            + (f"; unfinished {', '.join(partial)}" if partial else "")
        )
    return "\n".join(lines + [f"- note: {n}" for n in notes] + [f"- warning: {w}" for w in warnings])
