"""The section "Aggregate statistics": per benchmark and metric, the rliable aggregates with CIs,
P(X > Y) of the paper's comparisons, their plots, and IQM learning curves."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .figures import COLORS, write_png
from .runs import BENCHMARKS, COST_ONLY, METRICS, assign_rows, budget_line, count, method_budgets, score_of
from .stats import (
    AGGREGATES,
    COMPARISONS,
    Scores,
    benchmark_scores,
    estimate,
    interval_estimates,
    iqm,
    iqm_per_step,
    performance_profile,
    probability_of_improvement,
)


def improvement_sentence(x, y, point, ci, bench_title, heading, datasets) -> str:
    head = f"P({x.upper()} > {y.upper()}) = {estimate(point, ci)} on {bench_title} "
    head += f"({heading}, {count(datasets, 'dataset')})"
    if ci is None:
        return head + ": no CI (one seed per dataset), so no conclusion."
    if ci[0] > 0.5:
        return head + f": the CI lies above 0.5, {x.upper()} improves over {y.upper()}."
    if ci[1] < 0.5:
        return head + f": the CI lies below 0.5, {y.upper()} improves over {x.upper()}."
    return head + ": the CI includes 0.5, no evidence either way."


def iqm_curves(scores: Scores):
    """(steps, mean wall_s, (seeds, datasets, steps) scores) at the evaluation steps all its runs share."""
    flat = [r for row in scores.runs for r in row]
    if not all("step" in r.evals and "score" in r.evals for r in flat):
        return None
    steps = sorted(set.intersection(*[set(r.evals["step"].tolist()) for r in flat]))
    if not steps:
        return None
    at = lambda r, key: [r.evals[key][list(r.evals["step"]).index(s)] for s in steps]  # noqa: E731
    wall = np.mean([at(r, "wall_s") for r in flat], axis=0)
    return np.array(steps), wall, np.array([[at(r, "score") for r in row] for row in scores.runs])


def reevaluation_coverage(scored: dict) -> str:
    """Which runs the re-evaluated statistics are over, and on how many fresh episodes."""
    parts = []
    for a, sc in scored.items():
        episodes = sorted({int(r.reevaluated["episodes"]) for row in sc.runs for r in row})
        parts.append(
            f"{a.upper()} {count(len(sc.datasets), 'dataset')} × {count(len(sc.runs), 'seed')} "
            f"({' or '.join(map(str, episodes))} episodes each)"
        )
    return (
        "Over the runs whose policy_best.pt was re-evaluated (the evaluate_policy_best_*.json with the most "
        "episodes), the same seeds on each dataset: " + "; ".join(parts) + "."
    )


def selection_bias(runs, algos, title: str, unit: str, scale: float) -> str:
    """How far "best during training" drops when its policy plays fresh episodes: best_score minus the
    re-evaluated mean, over every run of `runs` (those with a re-evaluation), overall and per method.
    The best of several evaluations, picked on the very episodes it reports, is biased upward."""
    drops = {
        a: [(r.summary["best_score"] - score_of(r, "reevaluated")) / scale for r in runs if r.algo == a] for a in algos
    }
    drops = {a: d for a, d in drops.items() if d}
    every = [d for ds in drops.values() for d in ds]
    mean = float(np.mean(every))
    change = "drops by" if round(mean, 2) > 0 else "rises by" if round(mean, 2) < 0 else "stays within 0.005"
    return (
        f'Selection bias on {title}: "best during training" {change}'
        + (f" {abs(mean):.2f}" if round(mean, 2) else "")
        + f" ({unit}) when its policy plays fresh episodes (best − re-evaluated, mean over the "
        f"{count(len(every), 'run')} that have both; "
        + ", ".join(f"{a.upper()} {np.mean(d):+.2f} over {len(d)}" for a, d in drops.items())
        + ")."
    )


class Page:
    """The section's markdown lines and PNGs as they are written: `save` puts a figure in aggregates/ and shows it
    under its caption; `intervals` is rliable's bootstrap with the report's repetitions and seed."""

    def __init__(self, out: Path, reps: int, seed: int):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        self.out, self.reps, self.seed, self.plt = out, reps, seed, plt
        self.md, self.pngs = [], []

    def intervals(self, score_dict, func):
        return interval_estimates(score_dict, func, self.reps, self.seed)

    def save(self, fig, name, caption):
        """The figure to aggregates/<name>, shown in the markdown under its caption."""
        path = self.out / "aggregates" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        self.pngs.append(write_png(fig, path, dpi=110, bbox_inches="tight"))
        self.plt.close(fig)
        self.md.extend([f"*Figure: {caption}.*", "", f"![{caption}](aggregates/{name})", ""])


def aggregate(x):
    """IQM, mean, median and optimality gap of a runs x datasets matrix (AGGREGATES' order)."""
    from rliable import metrics

    return np.array(
        [iqm(x)[0], metrics.aggregate_mean(x), metrics.aggregate_median(x), metrics.aggregate_optimality_gap(x)]
    )


def aggregate_section(runs, algos, out: Path, reps: int, seed: int, plots: bool = True) -> tuple[list[str], list[Path]]:
    """The report's "Aggregate statistics" markdown and the PNGs it shows: per benchmark, the runs counted, then
    per metric (final, best, re-evaluated best) the aggregates, P(X > Y) and their plots, then IQM curves (the
    plots and the curves where `plots`)."""
    page = Page(out, reps, seed)
    rows_of, _, _ = assign_rows(runs)
    for bench, (title, unit, scale) in BENCHMARKS.items():
        datasets = [d for (table, _), d in sorted(rows_of.items(), key=lambda kv: str(kv[0])) if table == bench]
        per_algo = {a: benchmark_scores(runs, a, datasets) for a in algos}
        per_algo = {a: sc for a, sc in per_algo.items() if sc is not None}
        if not per_algo:
            continue
        page.md += [f"### {title}", ""] + runs_counted(runs, per_algo, datasets) + [""]
        budgets = method_budgets([r for sc in per_algo.values() for row in sc.runs for r in row], per_algo)
        cost_only = budget_line(budgets)[1] if budgets else set()
        reevaluated = [r for r in runs if r.dataset in datasets and score_of(r, "reevaluated") is not None]
        for metric, heading in METRICS.items():
            if metric == "reevaluated" and not reevaluated:
                continue  # no run of this benchmark was re-evaluated: the report as without the files
            scored = per_algo  # the runs with a `metric` score: all finished ones, or those re-evaluated
            if metric == "reevaluated":
                scored = {a: sc for a in per_algo if (sc := benchmark_scores(runs, a, datasets, metric)) is not None}
            bench_info = (bench, title, unit, scale)
            matrices, points, cis = aggregates_table(page, scored, metric, heading, unit, scale)
            poi, poi_cis = improvement_table(page, runs, scored, metric, heading, bench_info, cost_only)
            if metric == "reevaluated":
                page.md += [selection_bias(reevaluated, algos, title, unit, scale), ""]
            if plots:
                metric_plots(page, matrices, points, cis, poi, poi_cis, metric, heading, bench_info)
        if plots:
            iqm_curve_plots(page, {a: per_algo[a] for a, sc in per_algo.items() if len(sc.runs) >= 2}, bench, title,
                            unit, scale)  # fmt: skip
    return page.md, page.pngs


def runs_counted(runs, per_algo, datasets) -> list[str]:
    """A line per method: its runs in the statistics, and those left out (seeds beyond the common ones, unfinished)."""
    lines = []
    for a, sc in per_algo.items():
        unfinished = [
            f"`{r.dataset}` seed {r.seed}" for r in runs if r.algo == a and r.dataset in datasets and not r.finished
        ]
        line = (
            f"- {a.upper()}: {count(len(sc.runs) * len(sc.datasets), 'run')}, "
            f"{len(sc.datasets)} of {len(datasets)} datasets × {count(len(sc.runs), 'seed')}"
        )
        if len(sc.runs) < 2:
            line += "; no CIs: one seed per dataset (the bootstrap resamples seeds within a dataset)"
        if sc.left_out:
            line += f"; left out to give every dataset the same seeds: {', '.join(sc.left_out)}"
        if unfinished:
            line += f"; unfinished: {', '.join(unfinished)}"
        lines.append(line)
    return lines


def aggregates_table(page, scored, metric, heading, unit, scale):
    """The table of IQM, mean, median and optimality gap per method with 95% CIs; (matrices, points, cis)."""
    matrices = {a: sc.matrix(metric, scale) for a, sc in scored.items()}
    points, cis = page.intervals({a: matrices[a] for a in scored if len(scored[a].runs) >= 2}, aggregate)
    page.md += [f"**{heading[0].upper() + heading[1:]}** ({unit}; 95% CIs)", ""]
    if metric == "reevaluated":
        page.md += [reevaluation_coverage(scored), ""]
    page.md += ["| Method | " + " | ".join(AGGREGATES) + " |", "|---|" + "---|" * len(AGGREGATES)]
    for a, m in matrices.items():
        point = points[a] if a in points else aggregate(m)
        page.md.append(
            f"| {a.upper()} | "
            + " | ".join(estimate(point[i], cis[a][:, i] if a in cis else None) for i in range(len(AGGREGATES)))
            + " |"
        )
    page.md.append("")
    return matrices, points, cis


def improvement_table(page, runs, scored, metric, heading, bench_info, cost_only):
    """P(X > Y) of the paper's comparisons, each pair on the datasets both ran, the datasets a pair leaves out, and
    the FBC vs DT sentence (saying so where a budget is cost-only); returns the points and CIs."""
    _, title, _, scale = bench_info
    pairs, pair_datasets, sentences, notes = {}, {}, [], []
    for x, y in COMPARISONS:
        if x not in scored or y not in scored:
            continue
        common = [d for d in scored[x].datasets if d in scored[y].datasets]
        only = sorted(set(scored[x].datasets) ^ set(scored[y].datasets))
        if only:
            notes.append(
                f"{x.upper()} vs {y.upper()} leaves out {', '.join(f'`{d}`' for d in only)} "
                + ("(re-evaluated for one of them only)" if metric == "reevaluated" else "(run by one of them only)")
            )
        if not common:
            continue
        sx, sy = benchmark_scores(runs, x, common, metric), benchmark_scores(runs, y, common, metric)
        key = f"{x.upper()},{y.upper()}"
        pairs[key] = (sx.matrix(metric, scale), sy.matrix(metric, scale), len(sx.runs), len(sy.runs))
        pair_datasets[key] = len(common)
    with_ci = {k: [v[0], v[1]] for k, v in pairs.items() if min(v[2], v[3]) >= 2}
    poi, poi_cis = page.intervals(with_ci, probability_of_improvement)
    if pairs:
        page.md += ["| X vs Y | Datasets | P(X > Y) |", "|---|---|---|"]
        for key, (mx, my, _, _) in pairs.items():
            point = poi[key] if key in poi else probability_of_improvement(mx, my)
            ci = np.ravel(poi_cis[key]) if key in poi_cis else None
            page.md.append(
                f"| {key.replace(',', ' vs ')} | {pair_datasets[key]} | {estimate(float(np.squeeze(point)), ci)} |"
            )
            if key == "FBC,DT":
                sentence = improvement_sentence(
                    "fbc", "dt", float(np.squeeze(point)), ci, title, heading, pair_datasets[key]
                )
                if cost_only & {"fbc", "dt"}:  # the table's budget line, in the one sentence a reader quotes
                    sentence += (
                        f" But {' and '.join(sorted(a.upper() for a in cost_only & {'fbc', 'dt'}))} "
                        f"trained on a cost-only budget (a share of its paper budget under 1/{COST_ONLY} of "
                        "the largest), so this compares budgets, not methods."
                    )
                sentences.append(sentence)
        page.md.append("")
    page.md += [f"- {n}" for n in notes] + ([""] if notes else [])
    page.md += sentences + ([""] if sentences else [])
    return poi, poi_cis


def metric_plots(page, matrices, points, cis, poi, poi_cis, metric, heading, bench_info):
    """Interval estimates, probability of improvement and performance profiles, each named by its benchmark and
    metric in its title and caption (final and best look alike otherwise)."""
    from rliable import plot_utils

    bench, title, unit, _ = bench_info
    figure_title = f"{title}, {heading}"
    if points:
        fig, axes = plot_utils.plot_interval_estimates(
            {a.upper(): v for a, v in points.items()},
            {a.upper(): v for a, v in cis.items()},
            metric_names=AGGREGATES,
            algorithms=[a.upper() for a in points],
            xlabel=unit,
            xlabel_y_coordinate=-0.3,
            colors={a.upper(): COLORS.get(a, f"C{i}") for i, a in enumerate(points)},
        )
        # above rliable's metric titles (xx-large, over axes only 0.37 inches a method high)
        top = axes[0].get_position().y1 + 0.45 / fig.get_figheight()
        fig.suptitle(figure_title, y=top, va="bottom", fontsize="xx-large")
        page.save(
            fig,
            f"{bench}_{metric}_intervals.png",
            f"{figure_title}: IQM, mean, median and optimality gap ({unit}), 95% CIs",
        )
    if poi:
        ax = plot_utils.plot_probability_of_improvement(poi, poi_cis)
        ax.set_title(figure_title, fontsize=10)
        page.save(ax.figure, f"{bench}_{metric}_improvement.png", f"{figure_title}: P(X > Y), 95% CIs")
    if points:
        taus = np.linspace(0.0, max(1.0, max(float(matrices[a].max()) for a in points)), 81)
        profiles, profile_cis = page.intervals({a: matrices[a] for a in points}, lambda s: performance_profile(s, taus))
        fig, ax = page.plt.subplots(figsize=(5, 3.5))
        plot_utils.plot_performance_profiles(
            profiles,
            taus,
            performance_profile_cis=profile_cis,
            ax=ax,
            colors={a: COLORS.get(a, f"C{i}") for i, a in enumerate(profiles)},
            xlabel=f"{unit} (τ)",
            ylabel="fraction of runs > τ",
            labelsize=10,
            ticklabelsize=9,
        )
        ax.legend(ax.get_lines(), [a.upper() for a in profiles], fontsize=8)
        ax.set_title(figure_title, fontsize=10)
        page.save(fig, f"{bench}_{metric}_profiles.png", f"{figure_title}: performance profiles, 95% CIs")


def iqm_curve_plots(page, bootstrapped, bench, title, unit, scale):
    """IQM learning curves over gradient steps and wall-clock, with bootstrap bands, of the methods with CIs."""
    curves = {a: iqm_curves(sc) for a, sc in bootstrapped.items()}
    curves = {a: c for a, c in curves.items() if c is not None}
    if not curves:
        return
    iqms, iqm_cis = page.intervals({a: c[2] / scale for a, c in curves.items()}, iqm_per_step)
    for x_index, suffix, xlabel in (
        (0, "steps", "gradient steps"),
        (1, "wallclock", "wall-clock seconds (train + eval)"),
    ):
        fig, ax = page.plt.subplots(figsize=(5, 3.5))
        for i, (a, c) in enumerate(curves.items()):
            color = COLORS.get(a, f"C{i}")
            ax.plot(c[x_index], iqms[a], color=color, label=a.upper(), marker="o", ms=3)
            ax.fill_between(c[x_index], iqm_cis[a][0], iqm_cis[a][1], color=color, alpha=0.2, lw=0)
        ax.set(title=f"{title}: IQM of each evaluation", xlabel=xlabel, ylabel=f"IQM {unit}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        page.save(
            fig,
            f"{bench}_iqm_{suffix}.png",
            f"{title}: IQM learning curves against {xlabel}, every evaluation during training, 95% CIs",
        )
