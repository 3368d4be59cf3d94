"""What a review of report.py with hand-made run folders found, each with known numbers: the equal-time
sentence, the dense aggregates, the ablations' benchmarks, seeds that pair, runs of two settings, the
curves' units, the bold rule, and figures whose text fits."""

import json

import matplotlib.figure
import pytest
from test_report import make_run, md_row

import report


def edit(run, name, **fields):
    path = run / name
    path.write_text(json.dumps({**json.loads(path.read_text()), **fields}))
    return run


def setting_run(root, algo, dataset, seed, final, dataset_arg=None, **setting):
    """A run of an ablation profile: its config.json holds the setting."""
    folder = f"{algo}__{dataset}__{'_'.join(f'{k}{v}' for k, v in setting.items())}__s{seed}"
    return edit(
        make_run(root, algo, dataset, seed, final, dataset_arg=dataset_arg, folder=folder), "config.json", **setting
    )


def report_of(root, tmp_path, **args):
    """The report of `root`: without its PNGs, unless the test asks for them (plots=True)."""
    args = {"curves": False, "plots": False, **args}
    return report.main(report.Args(runs=str(root), out=str(tmp_path / "out"), bootstrap_reps=100, **args))


def test_equal_training_time_counts_every_evaluation_of_the_fastest_method(tmp_path):
    """FBC: evaluations 10 and 50 at steps 1000 and 2000, seeds of 30 s and 34 s; DT 100 s. All of FBC's
    evaluations are within its own training time: its best there is Table 1's best, 50."""
    root = tmp_path / "runs"
    for seed, seconds in ((0, 30.0), (1, 34.0)):
        edit(make_run(root, "fbc", "hopper-medium", seed, 50.0, best=10.0), "summary.json", best_score=50.0)
        edit(root / f"fbc__hopper-medium__s{seed}", "summary.json", train_seconds=seconds)
        edit(make_run(root, "dt", "hopper-medium", seed, 40.0, best=20.0), "summary.json", train_seconds=100.0)
    md = report_of(root, tmp_path, expected_seeds=2)
    assert md_row(md, "Table 1: sparsified D4RL, normalized score — best", "Hopper - Medium")[1] == "**50.00 ± 0.00**"
    assert (
        "- Hopper - Medium: within 34 s of training (the longest run of FBC, the method that trains in the least "
        "time), the best score reached: DT — (no evaluation that early), FBC 50.00 (mean over seeds)."
    ) in md


def test_the_dense_aggregates_compare_each_method_on_the_same_datasets(tmp_path):
    """FBC has dense runs on hopper-medium only, with the same scores as its sparse runs there; its sparse
    runs on walker2d-medium (81) must not enter its sparse IQM beside a dense IQM without them."""
    root = tmp_path / "runs"
    for seed in (0, 1, 2):
        for dataset in ("hopper-medium", "walker2d-medium"):
            make_run(root, "dt", dataset, seed, 50.0)
            setting_run(root, "dt", dataset, seed, 60.0, reward="dense")
        make_run(root, "fbc", "hopper-medium", seed, 31.0)
        make_run(root, "fbc", "walker2d-medium", seed, 81.0)
        setting_run(root, "fbc", "hopper-medium", seed, 31.0, reward="dense")
    md = report_of(root, tmp_path, expected_seeds=3)
    dense = md.split("### Dense vs sparse rewards")[1].split("###")[0]
    assert "| IQM FBC | 1 | 0.31 [0.31, 0.31] (3 seeds) | 0.31 [0.31, 0.31] (3 seeds) |" in dense
    assert "| IQM DT | 2 | 0.50 [0.50, 0.50] (3 seeds) | 0.60 [0.60, 0.60] (3 seeds) |" in dense
    assert "| P(DT > FBC) | 1 | 1.00 [1.00, 1.00] | 1.00 [1.00, 1.00] |" in dense  # on hopper-medium, both modes
    assert "each method on the datasets where it has runs with both rewards" in dense


def test_ablations_keep_minari_and_other_benchmarks_apart(tmp_path):
    """Data-size runs on a Minari set (score x100) and on a local robomimic file (success rate): one mean
    each, in tables of their own, never one mean of the two."""
    root = tmp_path / "runs"
    sets = (
        ("mujoco_hopper_medium-v0", "mujoco/hopper/medium-v0", "Minari normalized score x100", (60.0, 50.0), 20.0),
        ("lift_ph", "/data/lift_ph.hdf5", "success rate", (0.6, 0.4), 0.2),
    )
    for dataset, arg, unit, (fbc_score, dt_score), gain in sets:
        for seed in (0, 1):
            for algo, score in (("fbc", fbc_score), ("dt", dt_score)):
                edit(make_run(root, algo, dataset, seed, score, dataset_arg=arg), "summary.json", score=unit)
                run = setting_run(root, algo, dataset, seed, score - gain * (algo == "dt"), arg, data_fraction=0.5)
                edit(run, "summary.json", score=unit)
    md = report_of(root, tmp_path, expected_seeds=2)
    section = md.split("### How much data (fraction of the trajectories)")[1]
    assert "Minari datasets (Minari normalized score x100):" in section
    assert "Other datasets (success rate):" in section
    assert (
        "50%: +30.00 over 1 Minari dataset (Minari normalized score x100); "
        "50%: +0.40 over 1 other dataset (success rate)"
    ) in section
    assert "datasets datasets" not in md


def test_settings_that_share_no_seed_are_said_to_share_none(tmp_path):
    root = tmp_path / "runs"
    for seed in (0, 1, 2):  # the paper's runs
        edit(make_run(root, "dt", "hopper-medium", seed, 50.0), "config.json", context_len=20, benchmark="d4rl")
        make_run(root, "fbc", "hopper-medium", seed, 60.0)
    setting_run(root, "dt", "hopper-medium", 3, 30.0, context_len=20, benchmark="d4rl", condition_on_return=False)
    setting_run(root, "fbc", "hopper-medium", 3, 40.0, top_percent=1.0)
    md = report_of(root, tmp_path, expected_seeds=3)
    assert (
        "Runs with and without return conditioning share no seed (DT K=20 on Hopper - Medium), so nothing there "
        "is paired."
    ) in md
    assert "No dataset has runs with and without return conditioning" not in md
    assert "Best top percent by final score per dataset; FBC: its settings share no seed on Hopper - Medium." in md
    assert "FBC: ." not in md


def test_a_run_of_two_settings_is_named_and_said_to_be_left_out(tmp_path):
    root = tmp_path / "runs"
    make_run(root, "fbc", "hopper-medium", 0, 60.0)
    setting_run(root, "fbc", "hopper-medium", 0, 70.0, reward="dense")
    setting_run(root, "fbc", "hopper-medium", 0, 80.0, reward="dense", top_percent=5.0)
    md = report_of(root, tmp_path, expected_seeds=1)
    assert "2 runs of ablation settings are not in these tables" in md
    assert (
        "Left out: 1 run whose setting changes the options of two ablations (each table below varies one against "
        "the paper's setting, so it has no cell for them): FBC `hopper-medium` seed 0 (reward dense, top_percent 5.0)."
    ) in md


@pytest.fixture
def saved_figures(monkeypatch):
    """(path, figure) of every figure the report saves, checked as it is saved: its text inside it."""
    saved, savefig = [], matplotlib.figure.Figure.savefig

    def record(fig, path, *args, **kwargs):
        if kwargs.get("bbox_inches") != "tight":  # a tight bbox is the figure's extent grown to its text
            fig.canvas.draw()
            text = fig.get_tightbbox(fig.canvas.get_renderer())  # inches, as the figure's size
            width, height = fig.get_size_inches()
            saved.append(
                (
                    str(path),
                    text.x0 >= -0.01 and text.y0 >= -0.01 and text.x1 <= width + 0.01 and text.y1 <= height + 0.01,
                    fig.axes[0].get_ylabel(),
                    fig.axes[0].get_title(),
                )
            )
        return savefig(fig, path, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", record)
    return saved


def test_learning_curves_of_a_minari_set_are_labelled_with_its_score(tmp_path, saved_figures):
    root = tmp_path / "runs"
    for seed in (0, 1):
        for algo in ("fbc", "dt"):
            run = make_run(root, algo, "mujoco_hopper_medium-v0", seed, 50.0, dataset_arg="mujoco/hopper/medium-v0")
            edit(run, "summary.json", score="Minari normalized score x100")
    report_of(root, tmp_path, curves=True, plots=True)
    labels = {path.rsplit("/", 1)[1]: ylabel for path, _, ylabel, _ in saved_figures}
    assert labels["mujoco_hopper_medium-v0.png"] == "Minari normalized score x100"
    assert labels["mujoco_hopper_medium-v0_wallclock.png"] == "Minari normalized score x100"


def test_the_bold_rule_says_what_happens_on_average_rows(tmp_path):
    root = tmp_path / "runs"
    make_run(root, "fbc", "hopper-medium", 0, 90.0)  # 1 of the Medium rows: its 90 is not BC's 45 over 2
    make_run(root, "bc", "hopper-medium", 0, 50.0)
    make_run(root, "bc", "walker2d-medium", 0, 40.0)
    md = report_of(root, tmp_path, expected_seeds=1)
    row = md_row(md, "Table 1: sparsified D4RL, normalized score — final", "Medium Average")
    assert row == ["**45.00 ± 0.00** (2/3 sets)", "90.00 ± 0.00 (1/3 sets)"]
    assert "on an average row only among the methods that cover the most of its datasets" in md
    assert "Bold: best mean of the row." not in md


@pytest.mark.slow  # every figure of a report drawn and measured
def test_every_title_and_legend_fits_inside_its_figure(tmp_path, saved_figures):
    """A long local file name, Half Cheetah's longest row, and the conditioning plot's six lines."""
    root = tmp_path / "runs"
    long_name = "hopper_sac_replay_buffer_of_a_long_experiment_with_many_words_in_its_name"
    for seed in (0, 1):
        for algo in ("bc", "cql", "dt", "fbc", "fdt"):
            make_run(root, algo, "halfcheetah_medium_expert", seed, 50.0, dataset_arg="/d/halfcheetah_medium_expert.h5")
            make_run(root, algo, long_name, seed, 40.0, dataset_arg=f"/d/{long_name}.hdf5")
        for algo in ("dt", "fdt"):
            edit(make_run(root, algo, "hopper-medium", seed, 50.0), "config.json", context_len=20, benchmark="d4rl")
            for k in (1, 5, 20):
                setting_run(
                    root,
                    algo,
                    "hopper-medium",
                    seed,
                    30.0 + k,
                    context_len=k,
                    benchmark="d4rl",
                    condition_on_return=False,
                )
                if k != 20:
                    setting_run(root, algo, "hopper-medium", seed, 40.0 + k, context_len=k, benchmark="d4rl")
    report_of(root, tmp_path, curves=True, plots=True, expected_seeds=2)
    names = {path.rsplit("/", 1)[1] for path, *_ in saved_figures}
    assert {"halfcheetah_medium_expert.png", f"{long_name}.png", "conditioning__hopper_medium.png"} <= names
    assert [path for path, fits, *_ in saved_figures if not fits] == []
    titles = {path.rsplit("/", 1)[1]: title for path, _, _, title in saved_figures}
    assert titles["halfcheetah_medium_expert.png"] == "Half Cheetah - Medium Expert\n(halfcheetah_medium_expert)"
