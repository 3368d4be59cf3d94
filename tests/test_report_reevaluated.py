"""report.py's "best, re-evaluated on fresh episodes": hand-made run folders with the
`evaluate_policy_best_<eval seed>.json` files that `--evaluate <run>/policy_best.pt` writes.

    hopper-medium    FBC best 70 72 74, re-evaluated 65 66 67   DT best 50 x3, re-evaluated 40 42 44
    walker2d-medium  FBC best 80 x3, re-evaluated 78 x3         DT best 50 x3, never re-evaluated
    lift_mg_like     FBC best 1 x3, re-evaluated 0.9 0.8 0.8 (seed 0 has three files: 100 episodes at
                     eval seed 1000000 is the one; 20 episodes, and 100 at a higher eval seed, are not)
"""

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from test_report import make_run, md_row

import report
from reporting.aggregates import selection_bias
from reporting.runs import Run

# one pytest-xdist worker runs this file (pyproject's --dist loadgroup), so that its module fixture
# (the sweep's report) is made once, not once per worker
pytestmark = pytest.mark.xdist_group("test_report_reevaluated")

T1 = "Table 1: sparsified D4RL, normalized score — "
T2 = "Table 2: robomimic (MG), success rate — "
REEVALUATED = "best, re-evaluated on fresh episodes"


def write_evaluation(run, mean, episodes=100, eval_seed=1_000_000, policy="policy_best.pt", success=False):
    """The JSON `python algos/<algo>.py --evaluate <run>/<policy>` writes, with scores whose mean is `mean`."""
    if success:  # robomimic: 0/1 per episode
        scores = [1.0] * round(mean * episodes) + [0.0] * (episodes - round(mean * episodes))
    else:
        scores = [mean - 1.0, mean + 1.0] * (episodes // 2)
    config = json.loads((run / "config.json").read_text())
    record = {
        "policy": policy,
        "algo": config["algo"],
        "dataset": config["dataset"],
        "episodes": episodes,
        "seeds": list(range(eval_seed, eval_seed + episodes)),
        "returns": [100.0 * s for s in scores],
        "scores": scores,
        "mean": float(np.mean(scores)),
        "std": float(np.std(scores)),
        "eval_seed": eval_seed,
        "seed_offset": eval_seed,
    }
    path = run / f"evaluate_{Path(policy).stem}_{eval_seed}.json"
    path.write_text(json.dumps(record))
    return path


def make_sweep(root, evaluations=True):
    for seed in range(3):
        fbc = make_run(root, "fbc", "hopper-medium", seed, 60.0, best=70.0 + 2 * seed)
        dt = make_run(root, "dt", "hopper-medium", seed, 45.0, best=50.0)
        walker_fbc = make_run(root, "fbc", "walker2d-medium", seed, 75.0, best=80.0)
        make_run(root, "dt", "walker2d-medium", seed, 45.0, best=50.0)
        lift = make_run(root, "fbc", "lift_mg_like", seed, 0.7, best=1.0, dataset_arg="/data/lift_mg_like.hdf5")
        write_evaluation(fbc, 0.0, policy="policy_final.pt")  # the final policy's: not the best's, never read
        if evaluations:
            write_evaluation(fbc, 65.0 + seed)
            write_evaluation(dt, 40.0 + 2 * seed)
            write_evaluation(walker_fbc, 78.0)
            write_evaluation(lift, 0.9 if seed == 0 else 0.8, success=True)
            if seed == 0:
                write_evaluation(lift, 0.5, episodes=20, eval_seed=5, success=True)  # fewer episodes
                write_evaluation(lift, 0.1, eval_seed=2_000_000, success=True)  # as many, a higher eval seed
    return root


@pytest.fixture(scope="module")
def reevaluated(tmp_path_factory):
    root = make_sweep(tmp_path_factory.mktemp("runs"))
    (root / "dt__walker2d-medium__s0" / "evaluate_policy_best_7.json").write_text('{"episodes": 1')  # truncated
    out = tmp_path_factory.mktemp("results")
    md = report.main(report.Args(runs=str(root), out=str(out), expected_seeds=3, bootstrap_reps=200, plots=False))
    return md, out


def test_tables_1_and_2_get_the_re_evaluated_best_beside_best_and_final(reevaluated):
    md, out = reevaluated
    assert md_row(md, T1 + "best during training", "Hopper - Medium") == ["50.00 ± 0.00", "**72.00 ± 1.63**"]
    # DT 40 42 44; FBC 65 66 67; walker: FBC 78 x3, DT none re-evaluated
    assert md_row(md, T1 + REEVALUATED, "Hopper - Medium") == ["42.00 ± 1.63", "**66.00 ± 0.82**"]
    assert md_row(md, T1 + REEVALUATED, "Walker - Medium") == ["—", "**78.00 ± 0.00**"]
    # Lift: seed 0's 100-episode file at the lowest eval seed (0.9), seeds 1 and 2 at 0.8
    assert md_row(md, T2 + REEVALUATED, "Lift") == ["—", "**0.83 ± 0.05**"]
    titles = [line for line in md.splitlines() if line.startswith("## Table 1")]
    assert [t.split(" — ")[1] for t in titles] == ["final evaluation", "best during training", REEVALUATED]
    with open(out / "tables.csv") as f:
        cells = {(r["table"], r["metric"], r["row"], r["algo"]): r for r in csv.DictReader(f)}
    assert float(cells[("robomimic", "reevaluated", "Lift", "fbc")]["mean"]) == pytest.approx((0.9 + 0.8 + 0.8) / 3)
    assert cells[("d4rl", "reevaluated", "Walker - Medium", "dt")]["n"] == "0"


def test_the_aggregates_get_the_re_evaluated_best_and_the_selection_bias(reevaluated):
    md, _ = reevaluated
    d4rl = md.split("## Aggregate statistics")[1].split("### sparsified D4RL")[1].split("### ")[0]
    block = d4rl.split(f"**{REEVALUATED[0].upper() + REEVALUATED[1:]}** (D4RL normalized score / 100; 95% CIs)")[1]
    assert "DT 1 dataset × 3 seeds (100 episodes each); FBC 2 datasets × 3 seeds (100 episodes each)." in block
    fbc = next(line for line in block.splitlines() if line.startswith("| FBC |")).split(" | ")
    assert fbc[2].split(" ")[0] == "0.72"  # Mean: (65 + 66 + 67 + 3 x 78) / 6 / 100
    assert "P(FBC > DT) = 1.00 [1.00, 1.00] on sparsified D4RL (best, re-evaluated on fresh episodes, 1 dataset)" in md
    # drops: FBC 5 6 7 2 2 2, DT 10 8 6 (/100): 0.48 / 9 overall, 0.24 / 6, 0.24 / 3
    assert (
        'Selection bias on sparsified D4RL: "best during training" drops by 0.05 (D4RL normalized score / 100) '
        "when its policy plays fresh episodes (best − re-evaluated, mean over the 9 runs that have both; "
        "DT +0.08 over 3, FBC +0.04 over 6)."
    ) in d4rl
    robomimic = md.split("### robomimic (MG)")[1]
    assert "drops by 0.17 (success rate)" in robomimic and "FBC +0.17 over 3" in robomimic
    assert "evaluate_policy_best_7.json: not an evaluation of policy_best.pt with episodes and mean" in md


def test_without_re_evaluations_the_report_is_unchanged(tmp_path):
    """A folder whose runs have only the final policy's evaluation: the report of the same runs without it."""
    plain, with_final = tmp_path / "plain", tmp_path / "with_final"
    make_sweep(plain, evaluations=False)
    for path in plain.rglob("evaluate_*.json"):
        path.unlink()
    make_sweep(with_final, evaluations=False)
    texts = []
    for root in (plain, with_final):
        out = tmp_path / f"out_{root.name}"
        md = report.main(report.Args(runs=str(root), out=str(out), bootstrap_reps=100, plots=False))
        texts.append(md.replace(str(root), "<runs>"))
        assert "metric" in (out / "tables.csv").read_text() and "reevaluated" not in (out / "tables.csv").read_text()
    assert texts[0] == texts[1]
    assert "re-evaluated" not in texts[0] and "Selection bias" not in texts[0]


@pytest.mark.parametrize(
    "best, fresh, words",
    [
        ((60.0, 50.0), (50.0, 40.0), "drops by 0.10"),
        ((50.0, 40.0), (60.0, 50.0), "rises by 0.10"),
        ((50.0,), (50.2,), "stays within 0.005"),
    ],
)
def test_the_selection_bias_sentence_says_which_way_best_moved(best, fresh, words, tmp_path):
    """Best minus re-evaluated, in the aggregates' unit (score / 100): a negative mean is a rise, not a
    "drop by -0.10"; one that rounds to 0.00 says so."""
    runs = [
        Run(tmp_path, "fbc", "hopper-medium", seed, {}, {"best_score": b}, reevaluated={"mean": f})
        for seed, (b, f) in enumerate(zip(best, fresh))
    ]
    sentence = selection_bias(runs, ["fbc"], "sparsified D4RL", "D4RL normalized score / 100", 100.0)
    assert f'"best during training" {words} (D4RL normalized score / 100)' in sentence
