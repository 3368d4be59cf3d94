"""report.py's aggregate statistics (rliable) on hand-made run folders with known score distributions.

hopper-medium    FBC 90 92 94 96 150   DT 10 20 30 40 50   BC = DT   FDT 60 62 64 66 68   CQL 30 (seed 0 only)
walker2d-medium  FBC 70 72 74 76 78    DT 20 22 24 26 28   BC = DT   (no FDT)
lift_mg_like     FBC 0.7 x5 (a constant)
"""

import json
import re

import numpy as np
import pytest
import scipy.stats
from test_report import make_run

import report
from reporting.aggregates import aggregate_section
from reporting.runs import load_runs
from reporting.stats import iqm_per_step, performance_profile, probability_of_improvement

# one pytest-xdist worker runs this file (pyproject's --dist loadgroup), so that its module fixture
# (the sweep's report) is made once, not once per worker
pytestmark = pytest.mark.xdist_group("test_report_stats")

SWEEP = {
    ("fbc", "hopper-medium"): [90, 92, 94, 96, 150],
    ("dt", "hopper-medium"): [10, 20, 30, 40, 50],
    ("bc", "hopper-medium"): [10, 20, 30, 40, 50],
    ("fdt", "hopper-medium"): [60, 62, 64, 66, 68],
    ("cql", "hopper-medium"): [30],
    ("fbc", "walker2d-medium"): [70, 72, 74, 76, 78],
    ("dt", "walker2d-medium"): [20, 22, 24, 26, 28],
    ("bc", "walker2d-medium"): [20, 22, 24, 26, 28],
    ("fbc", "lift_mg_like"): [0.7] * 5,
}
REPS = 200


def make_sweep(root):
    for (algo, dataset), finals in SWEEP.items():
        for seed, final in enumerate(finals):
            make_run(
                root,
                algo,
                dataset,
                seed,
                float(final),
                dataset_arg="/data/lift_mg_like.hdf5" if dataset == "lift_mg_like" else None,
            )
    return root


@pytest.fixture(scope="module")
def text(tmp_path_factory):
    root = make_sweep(tmp_path_factory.mktemp("runs"))
    out = tmp_path_factory.mktemp("results")
    md = report.main(report.Args(runs=str(root), out=str(out), bootstrap_reps=REPS, plots=False))
    return md, out, root


def section(md, benchmark, heading):
    """The aggregate table and the P(X > Y) table of one benchmark and metric, as {label: cells}."""
    part = md.split("## Aggregate statistics")[1].split(f"### {benchmark}")[1].split("### ")[0]
    block = part.split(f"**{heading}**")[1].split("**")[0]
    rows = {}
    for line in block.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if line.startswith("| ") and not line.startswith("| Method") and not line.startswith("| X vs Y"):
            rows[cells[0]] = cells[1:]
    return rows, block


def parse(estimate):
    """'0.71 [0.62, 0.80]' -> (0.71, (0.62, 0.80)); '0.30' -> (0.30, None)."""
    m = re.fullmatch(r"(-?[\d.]+)(?: \[(-?[\d.]+), (-?[\d.]+)\])?", estimate)
    assert m, estimate
    return float(m[1]), (float(m[2]), float(m[3])) if m[2] else None


def test_iqm_is_the_25_percent_trimmed_mean_of_the_pooled_runs(text):
    md, _, _ = text
    rows, _ = section(md, "sparsified D4RL", "Final evaluation")
    pooled = np.array(SWEEP[("fbc", "hopper-medium")] + SWEEP[("fbc", "walker2d-medium")]) / 100
    iqm, ci = parse(rows["FBC"][0])
    assert iqm == pytest.approx(scipy.stats.trim_mean(pooled, 0.25), abs=0.005)
    assert iqm != pytest.approx(pooled.mean(), abs=0.005)  # 150 is an outlier the IQM trims
    assert parse(rows["FBC"][1])[0] == pytest.approx(pooled.mean(), abs=0.005)
    assert ci[0] <= iqm <= ci[1] and ci[1] > ci[0]


def test_probability_of_improvement_of_identical_and_disjoint_sets(text):
    md, _, _ = text
    rows, block = section(md, "sparsified D4RL", "Final evaluation")
    assert rows["FBC vs DT"][0] == "2" and parse(rows["FBC vs DT"][1]) == (
        1.0,
        (1.0, 1.0),
    )  # every FBC run > every DT run
    assert parse(rows["DT vs BC"][1])[0] == 0.5  # identical scores
    assert (
        "P(FBC > DT) = 1.00 [1.00, 1.00] on sparsified D4RL (final evaluation, 2 datasets): the CI lies above 0.5" in md
    )
    # FDT ran hopper-medium only: FBC vs FDT uses that one, and says which it left out
    assert rows["FBC vs FDT"][0] == "1"
    assert "FBC vs FDT leaves out `walker2d-medium` (run by one of them only)" in block


def test_a_constant_score_has_a_zero_width_ci(text):
    md, _, _ = text
    rows, _ = section(md, "robomimic (MG)", "Final evaluation")
    assert parse(rows["FBC"][0]) == (0.7, (0.7, 0.7))


def test_a_method_with_one_run_gets_no_ci_and_the_report_says_why(text):
    md, _, _ = text
    rows, _ = section(md, "sparsified D4RL", "Final evaluation")
    assert parse(rows["CQL"][0]) == (0.30, None)
    assert "- CQL: 1 run, 1 of 2 datasets × 1 seed; no CIs: one seed per dataset" in md
    assert parse(rows["FBC vs CQL"][1])[1] is None


def test_unequal_seeds_use_the_common_seeds_and_name_the_rest(tmp_path):
    root = tmp_path / "runs"
    make_run(root, "fbc", "hopper-medium", 0, 50.0)
    make_run(root, "fbc", "hopper-medium", 1, 60.0)
    make_run(root, "fbc", "hopper-medium", 2, 70.0)
    make_run(root, "fbc", "walker2d-medium", 0, 50.0)
    make_run(root, "fbc", "walker2d-medium", 1, 60.0)
    make_run(root, "fbc", "walker2d-medium", 2, 0.0, finished=False)
    md, _ = aggregate_section(load_runs(root)[0], ["fbc"], tmp_path / "out", REPS, 0, plots=False)
    line = next(line for line in md if line.startswith("- FBC"))
    assert "4 runs, 2 of 2 datasets × 2 seeds" in line
    assert "left out to give every dataset the same seeds: `hopper-medium` seed 2" in line
    assert "unfinished: `walker2d-medium` seed 2" in line


@pytest.mark.slow  # the aggregate PNGs, drawn three times
def test_pngs_are_written_and_the_same_seed_gives_the_same_report(text, tmp_path):
    _, _, root = text
    drawn = {}
    for name, seed in (("out", 0), ("again", 0), ("seed1", 1)):
        args = dict(bootstrap_reps=REPS, bootstrap_seed=seed, curves=False)
        drawn[name] = report.main(report.Args(runs=str(root), out=str(tmp_path / name), **args))
        drawn[name] = drawn[name].replace(str(tmp_path / name), "")
    pngs = sorted((tmp_path / "out" / "aggregates").glob("*.png"))
    names = {p.name for p in pngs}
    for metric in ("final", "best"):
        assert {
            f"d4rl_{metric}_intervals.png",
            f"d4rl_{metric}_improvement.png",
            f"d4rl_{metric}_profiles.png",
        } <= names
    assert {"d4rl_iqm_steps.png", "d4rl_iqm_wallclock.png"} <= names
    assert all(p.stat().st_size > 1000 for p in pngs)
    assert drawn["again"] == drawn["out"]
    assert drawn["seed1"].split("## Aggregate")[1] != drawn["out"].split("## Aggregate")[1]  # the seed is used


def test_the_vectorized_statistics_equal_rliables():
    from rliable import library as rly
    from rliable import metrics

    rng = np.random.default_rng(0)
    for shape_x, shape_y in (((5, 9), (5, 9)), ((3, 2), (5, 2))):
        x = rng.integers(0, 4, shape_x) / 4  # coarse values: ties within and across methods
        y = rng.integers(0, 4, shape_y) / 4
        assert probability_of_improvement(x, y) == pytest.approx(metrics.probability_of_improvement(x, y))
        assert probability_of_improvement(x, x) == 0.5
    for shape in ((5, 9, 11), (3, 7, 11), (2, 1, 11)):  # 45, 21, 2 runs: 0.25 n whole or not
        curves = rng.random(shape)
        assert np.allclose(iqm_per_step(curves), [metrics.aggregate_iqm(curves[..., t]) for t in range(11)])
    scores, taus = rng.random((5, 9)), np.linspace(0, 1, 21)
    assert np.array_equal(performance_profile(scores, taus), rly.score_distributions(scores, taus))


def make_setting_run(root, algo, dataset, seed, final, **setting):
    """A run of an ablation profile: its config.json says the setting (the folder name does not matter)."""
    run = make_run(
        root,
        algo,
        dataset,
        seed,
        float(final),
        folder=f"{algo}_{dataset}_{seed}_{'_'.join(map(str, setting.values()))}",
    )
    config = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**config, **setting}))
    return run


def test_ablation_runs_stay_out_of_the_paper_tables_and_get_their_sections(tmp_path):
    root = tmp_path / "runs"
    for seed in (0, 1):
        make_run(root, "fbc", "hopper-medium", seed, 60.0)  # the paper's setting
        make_run(root, "dt", "hopper-medium", seed, 50.0)
        make_setting_run(root, "fbc", "hopper-medium", seed, 70.0, reward="dense")
        make_setting_run(root, "dt", "hopper-medium", seed, 80.0, reward="dense")
        for p, score in ((1, 40.0), (50, 65.0)):
            make_setting_run(root, "fbc", "hopper-medium", seed, score, top_percent=float(p))
        make_setting_run(root, "dt", "hopper-medium", seed, 30.0, condition_on_return=False)
        for f, (fbc_score, dt_score) in ((0.1, (20.0, 30.0)), (0.5, (50.0, 45.0))):
            make_setting_run(root, "fbc", "hopper-medium", seed, fbc_score, data_fraction=f)
            make_setting_run(root, "dt", "hopper-medium", seed, dt_score, data_fraction=f)
    md = report.main(
        report.Args(runs=str(root), out=str(tmp_path / "out"), bootstrap_reps=100, plots=False, expected_seeds=2)
    )
    table1 = md.split("## Table 1: sparsified D4RL, normalized score — final evaluation")[1].split("##")[0]
    assert "| Hopper - Medium | 50.00 ± 0.00 | **60.00 ± 0.00** |" in table1  # DT, FBC: the paper's runs only
    assert "second run" not in md
    ablations = md.split("## Ablations")[1]
    assert (
        "DT − FBC (final score) is positive on 1 of 1 datasets with dense rewards, and on 0 of 1 with sparse ones."
        in ablations
    )
    assert "Best top percent by final score per dataset; FBC: Hopper - Medium 50%." in ablations
    assert "DT K=20: +20.00 over 1 sparsified D4RL dataset" in ablations
    assert (
        "FBC − DT (final score, mean over datasets) by data fraction: 10%: -10.00 over 1 sparsified D4RL dataset; "
        "50%: +5.00"
    ) in ablations
    assert "| Hopper - Medium |" in ablations and "FBC top 1%" in ablations


@pytest.mark.slow  # the ablation PNGs; the sections' place: test_ablation_runs_stay_out_of_the_paper_tables_...
def test_ablation_sections_have_the_paper_layout_plots_and_the_dense_aggregates(tmp_path):
    """Per benchmark a row per dataset and an average row; DT − FBC per dataset and reward mode; the
    dense rows' IQM and P(DT > FBC) with bootstrap CIs; a score-vs-setting PNG per swept dataset."""
    root = tmp_path / "runs"
    for seed in (0, 1):
        for dataset, shift in (("hopper-medium", 0.0), ("walker2d-medium", 10.0)):
            make_run(root, "fbc", dataset, seed, 60.0 + shift + seed)
            make_run(root, "dt", dataset, seed, 50.0 + shift + seed)
            make_setting_run(root, "fbc", dataset, seed, 70.0 + shift + seed, reward="dense")
            make_setting_run(root, "dt", dataset, seed, 80.0 + shift + seed, reward="dense")
            make_setting_run(root, "dt", dataset, seed, 30.0 + shift, context_len=5)
        make_setting_run(root, "fbc", "hopper-medium", seed, 40.0 + seed, top_percent=1.0)  # one dataset swept
        make_setting_run(root, "fdt", "hopper-medium", seed, 45.0, top_percent=1.0)
        make_setting_run(root, "fdt", "hopper-medium", seed, 55.0 - seed, top_percent=50.0)
    make_setting_run(root, "fbc", "hopper-medium-replay", 0, 30.0, top_percent=1.0)  # a second split: Table 1's groups
    out = tmp_path / "out"
    md = report.main(report.Args(runs=str(root), out=str(out), bootstrap_reps=200, expected_seeds=2))
    dense = md.split("### Dense vs sparse rewards")[1].split("###")[0]
    assert ("| Dataset | DT sparse | DT dense | FBC sparse | FBC dense | DT − FBC (sparse / dense) |") in dense
    assert (
        "| Hopper - Medium | 50.50 ± 0.50 (n=2) | 80.50 ± 0.50 (n=2) | 60.50 ± 0.50 (n=2) | 70.50 ± 0.50 (n=2) "
        "| -10.00 / +10.00 |" in dense
    )
    assert (
        "| **Medium Average** | 55.50 (2/3 sets) | 85.50 (2/3 sets) | 65.50 (2/3 sets) | 75.50 (2/3 sets) | |" in dense
    )
    assert "| **Total Average** | 55.50 (2/9 sets) |" in dense  # Table 1's group and total rows
    assert "| IQM DT | 2 | 0.55 [0.55, 0.56] (2 seeds) | 0.85 [0.85, 0.86] (2 seeds) |" in dense
    assert "| IQM FBC | 2 | 0.66 [0.65, 0.66] (2 seeds) | 0.76 [0.75, 0.76] (2 seeds) |" in dense
    assert "| P(DT > FBC) | 2 | 0.00 [0.00, 0.00] | 1.00 [1.00, 1.00] |" in dense
    assert "positive on 2 of 2 datasets with dense rewards, and on 0 of 2 with sparse ones" in dense
    filt = md.split("### How much to filter (top percent)")[1].split("###")[0]
    assert "Walker" not in filt  # only the datasets the sweep ran on
    labels = [
        line.split(" | ")[0].strip("| ") for line in filt.splitlines() if line.startswith("| ") and "---" not in line
    ]
    assert labels == [
        "Dataset",
        "Hopper - Medium",
        "**Medium Average**",
        "Hopper - Medium Replay",
        "**Medium-Replay Average**",
        "**Total Average**",
    ]  # the paper's order, not the alphabet's
    assert (
        "| Hopper - Medium | 40.50 ± 0.50 (n=2) | 60.50 ± 0.50 (n=2) | 45.00 ± 0.00 (n=2) | 54.50 ± 0.50 (n=2) |"
        in filt
    )
    assert "![filter__hopper_medium](ablations/filter__hopper_medium.png)" in filt
    cond = md.split("### Return conditioning and context length")[1].split("###")[0]
    assert "| **Medium Average** | 35.00 (2/3 sets) | 55.50 (2/3 sets) |" in cond  # K = 5 against the paper's K = 20
    names = {p.name for p in (out / "ablations").glob("*.png")}
    assert names == {"filter__hopper_medium.png", "conditioning__hopper_medium.png", "conditioning__walker_medium.png"}


def test_ablation_sentences_compare_settings_on_the_seeds_they_share(tmp_path):
    """A sweep still running: top 1% has seed 0 only. Against top 10%'s seed 0 it loses (40 < 60),
    though top 10%'s mean over both its seeds (35) is lower; DT − FBC pairs seeds the same way."""
    root = tmp_path / "runs"
    make_run(root, "fbc", "hopper-medium", 0, 60.0)
    make_run(root, "fbc", "hopper-medium", 1, 10.0)
    make_setting_run(root, "fbc", "hopper-medium", 0, 40.0, top_percent=1.0)
    make_run(root, "dt", "hopper-medium", 1, 20.0)  # seed 1 only: paired with FBC's 10
    make_setting_run(root, "fbc", "hopper-medium", 0, 60.0, reward="dense")
    make_setting_run(root, "dt", "hopper-medium", 0, 70.0, reward="dense")
    md = report.main(report.Args(runs=str(root), out=str(tmp_path / "out"), bootstrap_reps=100, plots=False))
    assert "Best top percent by final score per dataset; FBC: Hopper - Medium 10%." in md
    assert (
        "| Hopper - Medium | 20.00 ± 0.00 (n=1) | 70.00 ± 0.00 (n=1) | 35.00 ± 25.00 (n=2) | 60.00 ± 0.00 (n=1) "
        "| +10.00 / +10.00 |" in md
    )


def test_ablation_rows_keep_each_dataset_apart(tmp_path):
    """A local file that fits a registered set's row gets a row of its own, as in the paper tables;
    lift-mg-dense is lift-mg's row (its shaped rewards); and a DT's K counts by its config's
    benchmark where the name says nothing."""
    root = tmp_path / "runs"
    make_run(root, "fbc", "hopper-medium", 0, 60.0)
    make_setting_run(root, "fbc", "hopper-medium", 0, 90.5, top_percent=5.0)
    make_run(root, "fbc", "hopper_medium", 0, 10.0, dataset_arg="data/hopper_medium.hdf5")
    make_setting_run(root, "fbc", "hopper_medium", 0, 10.5, top_percent=5.0)
    make_run(root, "fbc", "lift-mg", 0, 0.6)
    make_setting_run(root, "fbc", "lift-mg-dense", 0, 0.8, reward="dense")
    make_run(root, "fbc", "lift-mg-dense", 0, 0.3, folder="z_last")  # sparse on the dense file: not lift-mg's row
    for k, score in ((20, 50.0), (5, 30.0)):  # no split in the file's name: no row of the paper's tables
        make_setting_run(root, "dt", "hopper_sac", 0, score, benchmark="d4rl", context_len=k)
    md = report.main(report.Args(runs=str(root), out=str(tmp_path / "out"), bootstrap_reps=100, plots=False))
    filt = md.split("### How much to filter (top percent)")[1].split("###")[0]
    assert "| Hopper - Medium | 90.50 ± 0.00 (n=1) | 60.00 ± 0.00 (n=1) |" in filt
    assert (
        "| `hopper_medium` | 10.50 ± 0.00 (n=1) | 10.00 ± 0.00 (n=1) |"
        in filt.split("Other datasets (the score its script logs):")[1]
    )
    dense = md.split("### Dense vs sparse rewards")[1].split("###")[0]
    assert "| Lift | 0.60 ± 0.00 (n=1) | 0.80 ± 0.00 (n=1) |" in dense
    assert "0.30" not in dense  # lift-mg-dense's sparse run is neither lift-mg's nor a row: nothing swept there
    cond = md.split("### Return conditioning and context length")[1].split("###")[0]
    assert "| `hopper_sac` | 30.00 ± 0.00 (n=1) | 50.00 ± 0.00 (n=1) |" in cond
    assert "second run" not in md


def test_an_ablation_that_mixes_budgets_says_so(tmp_path):
    """A quick sweep's 10% run beside a paper-budget 100% run: the difference is not the data alone."""
    root = tmp_path / "runs"
    make_run(root, "fbc", "hopper-medium", 0, 60.0)  # 2 x 1000 steps
    quick = make_setting_run(root, "fbc", "hopper-medium", 0, 40.0, data_fraction=0.1)
    make_run(root, "fbc", "lift-mg", 0, 0.6)  # another dataset, another budget: no mix
    quick_lift = make_setting_run(root, "fbc", "lift-mg", 0, 0.4, data_fraction=0.1)
    for run in (root / "fbc__lift-mg__s0", quick_lift):
        config = json.loads((run / "config.json").read_text())
        (run / "config.json").write_text(json.dumps({**config, "steps_per_epoch": 4000, "batch_size": 100}))
    md = report.main(report.Args(runs=str(root), out=str(tmp_path / "a"), bootstrap_reps=100, plots=False))
    assert "Mixed budgets" not in md  # Hopper's configs have no batch size: nothing to compare there
    for run, steps in ((root / "fbc__hopper-medium__s0", 1000), (quick, 500)):
        config = json.loads((run / "config.json").read_text())
        (run / "config.json").write_text(json.dumps({**config, "steps_per_epoch": steps, "batch_size": 100}))
    md = report.main(report.Args(runs=str(root), out=str(tmp_path / "b"), bootstrap_reps=100, plots=False))
    section = md.split("### How much data (fraction of the trajectories)")[1]
    assert "**Mixed budgets**: FBC on Hopper - Medium: 1,000 steps × batch 100 and 2,000 steps × batch 100." in section


def test_ablation_sentences_average_within_a_benchmark(tmp_path):
    """A normalized score (×100) and a success rate (0–1) do not average: one mean per benchmark."""
    root = tmp_path / "runs"
    for dataset, with_return, without in (("hopper-medium", 50.0, 30.0), ("lift-mg", 0.6, 0.2)):
        make_run(root, "dt", dataset, 0, with_return)
        make_setting_run(root, "dt", dataset, 0, without, condition_on_return=False)
    md = report.main(report.Args(runs=str(root), out=str(tmp_path / "out"), bootstrap_reps=100, plots=False))
    assert (
        "Return conditioning minus none (final score, mean over datasets): DT K=1: +0.40 over 1 robomimic (MG) "
        "dataset; DT K=20: +20.00 over 1 sparsified D4RL dataset."
    ) in md


def test_no_ablation_section_without_ablation_runs(text):
    md, _, _ = text
    assert "## Ablations" not in md


@pytest.mark.slow  # five trainings; the fast tier reads real outputs kept in tests/data (test_report_bytes.py)
def test_report_reads_the_real_output_of_every_script(d4rl_file, tmp_path):
    """Not hand-made folders: what bc, fbc, cql, dt (two targets: its score@ columns) and fdt write."""
    import bc
    import cql
    import dt
    import fbc
    import fdt
    import test_bc
    import test_cql
    import test_dt

    root = tmp_path / "runs"
    for seed in (0, 1):
        for module in (bc, fbc):
            module.main(test_bc.tiny(module, d4rl_file, root / f"{module.__name__}_{seed}", seed=seed, epochs=1))
        cql.main(test_cql.tiny(d4rl_file, root / f"cql_{seed}", seed=seed, epochs=1))
        for module in (dt, fdt):
            module.main(
                test_dt.tiny_args(
                    module,
                    d4rl_file,
                    root / f"{module.__name__}_{seed}",
                    seed=seed,
                    epochs=1,
                    target_return=(3600.0, 1800.0),
                )
            )
    md = report.main(report.Args(runs=str(root), out=str(tmp_path / "out"), bootstrap_reps=100, expected_seeds=2))
    other = md.split("## Other datasets (the score each script logs) — final evaluation")[1].split("##")[0]
    row = next(line for line in other.splitlines() if line.startswith("| `hopper_tiny`"))
    cells = [c.strip() for c in row.strip("|").split("|")][1:]
    assert len(cells) == 5 and all(re.fullmatch(r"\*{0,2}-?\d+\.\d\d ± \d+\.\d\d\*{0,2}", c) for c in cells), row
    cost = md.split("## Cost")[1].split("##")[0]
    assert all(f"| {a} | 2 |" in cost for a in ("BC", "CQL", "DT", "FBC", "FDT"))
    assert "10 finished and 0 unfinished runs" in md and "warning" not in md
    assert sorted(p.name for p in (tmp_path / "out" / "curves").glob("*.png")) == [
        "hopper_tiny.png",
        "hopper_tiny_wallclock.png",
    ]


def set_summary(run, **fields):
    summary = json.loads((run / "summary.json").read_text())
    (run / "summary.json").write_text(json.dumps({**summary, **fields}))


def test_the_equal_training_time_sentence_matches_a_hand_computation(tmp_path):
    root = tmp_path / "runs"
    # FBC: 2000 steps in 6.67 s, scores 60 at step 1000 (3.33 s), 70 at 2000 (6.67 s)
    # DT: 2000 steps in 12 s, scores 40 / 80 at step 1000 (6 s), 90 at 2000 (12 s): only its first counts
    for seed in (0, 1):
        make_run(root, "fbc", "hopper-medium", seed, 70.0, best=60.0)
        set_summary(make_run(root, "dt", "hopper-medium", seed, 90.0, best=(40.0, 80.0)[seed]), train_seconds=12.0)
    md = report.main(report.Args(runs=str(root), out=str(tmp_path / "out"), bootstrap_reps=100, plots=False))
    assert (
        "- Hopper - Medium: within 7 s of training (the longest run of FBC, the method that trains in the least time), "
        "the best score reached: "
        "DT 60.00, FBC 70.00 (mean over seeds)."
    ) in md
