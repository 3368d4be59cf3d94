"""What labels a page of results, from the runs alone: the provenance table at the top of report.md
(runs, seeds, data, budgets, evaluation episodes, hardware), the top heading (--title), a caption per
aggregate plot that names its metric, and PNGs small enough for the docs site."""

import json

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from test_report import make_run  # noqa: E402

import report  # noqa: E402
from reporting import figures  # noqa: E402
from reporting.figures import MAX_PNG_BYTES, write_png  # noqa: E402

REPS = 100


def edit(run, name, **fields):
    path = run / name
    path.write_text(json.dumps({**json.loads(path.read_text()), **fields}))
    return run


def budgeted_run(root, algo, dataset, seed, final, dataset_arg, **config):
    """A run whose config.json holds its budget and evaluation episodes, as the scripts write them."""
    defaults = {"batch_size": 100, "eval_episodes": 10, "final_eval_episodes": 20}
    return edit(
        make_run(root, algo, dataset, seed, final, dataset_arg=dataset_arg), "config.json", **{**defaults, **config}
    )


def report_of(root, tmp_path, **args):
    """The report of `root`: without its PNGs, unless the test asks for them (plots=True)."""
    args = {"curves": False, "plots": False, **args}
    return report.main(report.Args(runs=str(root), out=str(tmp_path / "out"), bootstrap_reps=REPS, **args))


def provenance(md):
    """The provenance table's rows, key -> value."""
    lines = md.split("| Provenance | |\n|---|---|\n")[1].split("\n\n")[0].splitlines()
    return dict(line.strip("| ").split(" | ", 1) for line in lines)


@pytest.fixture
def sweep(tmp_path):
    """BC and FBC on two local Hopper files, seeds 0 and 1; DT at K 20 on one, seed 0 only, and an
    unfinished FBC seed 2; a data-size ablation run of FBC on a Lift file, with a budget of its own."""
    root = tmp_path / "runs"
    for seed in (0, 1):
        for algo in ("bc", "fbc"):
            for name in ("hopper_medium", "hopper_medium_replay"):
                budgeted_run(root, algo, name, seed, 50.0, f"/data/{name}.hdf5")
    budgeted_run(
        root,
        "dt",
        "hopper_medium",
        0,
        40.0,
        "/data/hopper_medium.hdf5",
        batch_size=64,
        context_len=20,
        benchmark="d4rl",
        precision="fp32",  # what --precision auto resolved to
    )
    unfinished = make_run(root, "fbc", "hopper_medium", 2, 0.0, finished=False, dataset_arg="/data/hopper_medium.hdf5")
    edit(unfinished, "config.json", batch_size=100, eval_episodes=10, final_eval_episodes=20)
    ablation = budgeted_run(
        root, "fbc", "lift_mg_like", 0, 0.5, "/data/lift_mg_like.hdf5", data_fraction=0.5, epochs=4, eval_episodes=5
    )
    edit(ablation, "config.json", final_eval_episodes=50)
    return root


def test_the_provenance_names_runs_seeds_data_budgets_and_evaluations(sweep, tmp_path):
    rows = provenance(report_of(sweep, tmp_path, expected_seeds=2))
    assert rows == {
        "runs folder": f"`{sweep}`",
        "runs": "10 in the paper's setting (9 finished, 1 unfinished); 1 of ablation settings",
        "seeds": "BC 0, 1; DT 0; FBC 0, 1, 2",
        "data, D4RL": "`hopper_medium.hdf5`, `hopper_medium_replay.hdf5`",  # a file by its name, not its folder
        "data, robomimic": "`lift_mg_like.hdf5`",
        "budget, BC": "2,000 steps × 100; 10 episodes an evaluation, 20 at the end",
        "budget, DT": "2,000 steps × 64 × K 20; 10 episodes an evaluation, 20 at the end; fp32",
        "budget, FBC": "2,000 steps × 100 or 4,000 steps × 100; "
        "10 episodes an evaluation, 20 at the end or 5 episodes an evaluation, 50 at the end",
        "hardware": "not recorded",
    }


def test_the_provenance_is_the_first_thing_under_the_title(sweep, tmp_path):
    md = report_of(sweep, tmp_path)
    assert md.startswith(f"# Results of `{sweep}`\n\n| Provenance | |\n")
    assert md.index("| Provenance |") < md.index("## Table 1")


def test_the_seeds_of_methods_that_ran_the_same_ones_are_named_once(tmp_path):
    root = tmp_path / "runs"
    for seed in (0, 1, 2):
        for algo in ("bc", "dt"):
            budgeted_run(root, algo, "hopper-medium", seed, 50.0, "hopper-medium")
    assert provenance(report_of(root, tmp_path))["seeds"] == "0, 1, 2"


def test_the_hardware_is_read_from_the_runs_config(tmp_path):
    root = tmp_path / "runs"
    for seed in (0, 1):
        edit(
            budgeted_run(root, "bc", "hopper-medium", seed, 50.0, "hopper-medium"),
            "config.json",
            hardware="GPU model Y",
        )
    assert provenance(report_of(root, tmp_path))["hardware"] == "GPU model Y"
    run = budgeted_run(root, "fbc", "hopper-medium", 0, 50.0, "hopper-medium")  # one that predates the key
    assert provenance(report_of(root, tmp_path))["hardware"] == "GPU model Y (2 runs); not recorded (1 run)"
    edit(run, "config.json", hardware="CPU model X | 2 cores")
    rows = provenance(report_of(root, tmp_path))
    assert rows["hardware"] == r"CPU model X \| 2 cores (1 run); GPU model Y (2 runs)"  # the | kept inside its cell


def test_runs_without_a_budget_in_their_config_say_so(tmp_path):
    root = tmp_path / "runs"
    make_run(root, "bc", "hopper-medium", 0, 50.0)  # no batch_size, no eval_episodes
    rows = provenance(report_of(root, tmp_path))
    assert rows["budget, BC"] == "steps and batch not recorded; evaluation episodes not recorded"


def test_an_empty_runs_folder_still_says_where_it_looked(tmp_path):
    rows = provenance(report_of(tmp_path / "nothing", tmp_path))
    assert rows == {
        "runs folder": f"`{tmp_path / 'nothing'}`",
        "runs": "0 in the paper's setting (0 finished, 0 unfinished)",
        "seeds": "—",
        "hardware": "not recorded",
    }


def test_the_title_is_the_default_a_given_one_or_none(sweep, tmp_path):
    assert report_of(sweep, tmp_path).startswith(f"# Results of `{sweep}`\n")
    given = report_of(sweep, tmp_path, title="Quick profile")
    assert given.startswith("# Quick profile\n\n| Provenance |")
    none = report_of(sweep, tmp_path, title="")
    assert none.startswith("| Provenance |")
    assert [line for line in none.splitlines() if line.startswith("# ")] == []
    assert (tmp_path / "out" / "report.md").read_text() == none


def test_the_title_on_the_command_line(sweep, tmp_path):
    import tyro

    args = tyro.cli(report.Args, args=["--runs", str(sweep), "--out", str(tmp_path / "o"), "--title", ""])
    assert args.title == ""
    assert tyro.cli(report.Args, args=[]).title is None


def test_each_aggregate_plot_has_a_caption_naming_its_benchmark_and_metric(sweep, tmp_path):
    stale = tmp_path / "out" / "aggregates" / "robomimic_final_intervals.png"  # from an earlier report
    stale.parent.mkdir(parents=True)
    stale.write_bytes(b"not this report's")
    md = report_of(sweep, tmp_path, expected_seeds=2, plots=True)
    aggregates = md.split("## Aggregate statistics")[1].split("\n## ")[0]
    images = [line for line in aggregates.splitlines() if line.startswith("![")]
    written = sorted(p.name for p in (tmp_path / "out" / "aggregates").glob("*.png") if p != stale)
    assert sorted(line.split("(aggregates/")[1].rstrip(")") for line in images) == written
    assert "robomimic_final_intervals.png" not in md
    captions = {line.split("](aggregates/")[1].rstrip(")"): line[2:].split("](")[0] for line in images}
    for metric, heading in (("final", "final evaluation"), ("best", "best during training")):
        for plot in ("intervals", "improvement", "profiles"):
            assert captions[f"d4rl_{metric}_{plot}.png"].startswith(f"sparsified D4RL, {heading}: ")
    assert captions["d4rl_final_profiles.png"] != captions["d4rl_best_profiles.png"]
    assert "every evaluation during training" in captions["d4rl_iqm_steps.png"]
    lines = aggregates.splitlines()
    for i, line in enumerate(lines):  # each image under its caption, as text a reader sees
        if line.startswith("!["):
            assert lines[i - 2] == f"*Figure: {line[2:].split('](')[0]}.*"
    # the final evaluation's plots follow its own table, before the best's table
    assert aggregates.index("d4rl_final_profiles.png") < aggregates.index("**Best during training**")


def test_the_figures_name_their_metric_inside_them(sweep, tmp_path, monkeypatch):
    titles, savefig = {}, matplotlib.figure.Figure.savefig

    def record(fig, path, *args, **kwargs):
        texts = [fig.get_suptitle()]
        titles[str(path).rsplit("/", 1)[1]] = texts + [ax.get_title() for ax in fig.axes]
        return savefig(fig, path, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", record)
    report_of(sweep, tmp_path, expected_seeds=2, plots=True)
    for metric, heading in (("final", "final evaluation"), ("best", "best during training")):
        for plot in ("intervals", "improvement", "profiles"):
            assert f"sparsified D4RL, {heading}" in titles[f"d4rl_{metric}_{plot}.png"]


@pytest.mark.slow  # every PNG of a report; the rule itself: test_a_png_over_the_limit_...
def test_every_png_of_a_report_is_under_the_docs_limit(sweep, tmp_path):
    report_of(sweep, tmp_path, curves=True, plots=True, expected_seeds=2)
    pngs = sorted((tmp_path / "out").rglob("*.png"))
    assert {p.parent.name for p in pngs} == {"curves", "aggregates"}
    assert all(1000 < p.stat().st_size < 300_000 for p in pngs), {p.name: p.stat().st_size for p in pngs}


def test_a_png_over_the_limit_is_written_again_at_a_lower_resolution(tmp_path, monkeypatch):
    """Noise does not compress: at 200 dpi this 6 × 6 inch figure is about 1.4 MB."""
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.imshow(np.random.default_rng(0).random((1200, 1200, 3)), interpolation="nearest")
    path = write_png(fig, tmp_path / "noise.png", dpi=200)
    assert 100_000 < path.stat().st_size <= MAX_PNG_BYTES
    fig.savefig(tmp_path / "full.png", dpi=200)
    assert (tmp_path / "full.png").stat().st_size > MAX_PNG_BYTES  # so the limit did apply
    plt.close(fig)


@pytest.mark.slow  # every PNG of a report; the rule itself: test_a_png_over_the_limit_...
def test_every_png_a_report_writes_keeps_the_limit(sweep, tmp_path, monkeypatch):
    """With a limit below what the plots take at their resolution, each is written smaller."""
    monkeypatch.setattr(figures, "MAX_PNG_BYTES", 25_000)
    report_of(sweep, tmp_path, curves=True, plots=True, expected_seeds=2)
    sizes = {p.name: p.stat().st_size for p in (tmp_path / "out").rglob("*.png")}
    assert max(sizes.values()) <= 25_000, sizes
    assert min(sizes.values()) > 1000


def test_a_published_report_holds_no_path_of_the_machine_that_made_it(tmp_path, monkeypatch):
    # the runs folder as given on the command line; each data file by its registered name, Minari id or file name
    root = tmp_path / "runs"
    budgeted_run(root, "bc", "hopper-medium", 0, 50.0, "hopper-medium")
    budgeted_run(root, "fbc", "hopper_medium_replay", 0, 50.0, f"{tmp_path}/data/hopper_medium_replay.hdf5")
    budgeted_run(root, "fbc", "mujoco_hopper_medium-v0", 0, 50.0, "mujoco/hopper/medium-v0")
    monkeypatch.chdir(tmp_path)
    md = report.main(report.Args(runs="runs", out="out", bootstrap_reps=50, curves=False))
    rows = provenance(md)
    assert rows["runs folder"] == "`runs`" and md.startswith("# Results of `runs`\n")
    assert rows["data, D4RL"] == "`hopper-medium`, `hopper_medium_replay.hdf5`"
    assert rows["data, Minari"] == "`mujoco/hopper/medium-v0`"  # BC records no benchmark: its --dataset tells
    assert str(tmp_path) not in md and str(tmp_path) not in (tmp_path / "out" / "tables.csv").read_text()
