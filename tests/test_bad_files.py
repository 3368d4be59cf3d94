"""Bad data files derived by rule, not listed: from the good small file of each layout (conftest's `d4rl_file`,
`robomimic_file`), every array, and robomimic's env_args, is dropped, given another rank, turned into integers
and into bytes, widened and narrowed, emptied and given a NaN or an inf. Each variant is refused with one line
(common.DatasetError, where the file is loaded or where its env is made, both before a run folder exists) or
trains as the same values stored as the good file stores them do (integers are converted).

In process for every variant (the fast tier a sample of each layout, the full suite all of them), and end to
end through bc, cql and dt for a sample: exit 1, one `error:` line, no traceback, no run folder; or a finished
run. Minari datasets get the same checks on their episodes.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from fixtures import LIFT_ENV_ARGS_JSON, make_minari_hopper, run_script, runner_params, write_d4rl

import common
from common import DatasetError

ROOT = Path(__file__).resolve().parents[1]

pytestmark = [
    pytest.mark.filterwarnings("ignore:.*is out of date:DeprecationWarning"),  # Hopper-v4, on purpose
    pytest.mark.usefixtures("isolated_cache"),
]

RULES = ("drop", "rank_up", "rank_down", "integer", "bytes", "widen", "narrow", "empty", "nan", "inf")
ROBOMIMIC_ARRAYS = [f"{o}/{k}" for o in ("obs", "next_obs") for k in common.ROBOMIMIC_OBS_KEYS] + [
    "actions",
    "rewards",
    "dones",
]
# integer observations of the parts robomimic's env check fingerprints (make_robomimic_env: the object's
# position relative to the gripper) no longer match robosuite's: refused when the env is made
INTEGER_REFUSED = {"obs/robot0_eef_pos", "obs/object"}


def derive(array: np.ndarray, rule: str) -> np.ndarray | None:
    """`array` changed by `rule`; None: dropped. widen / narrow: one column more or less (one row, 1-D)."""
    if rule == "drop":
        return None
    if rule == "rank_up":
        return array[..., None]
    if rule == "rank_down":
        return array[:, 0] if array.ndim == 2 else array[0]
    if rule == "integer":
        return array.astype(np.int32)
    if rule == "bytes":
        return array.astype("S16")
    if rule in ("widen", "narrow"):
        if array.ndim == 1:
            return np.concatenate([array, array[-1:]]) if rule == "widen" else array[:-1]
        return np.concatenate([array, array[:, -1:]], axis=1) if rule == "widen" else array[:, :-1]
    if rule == "empty":
        return array[:0]
    poisoned = array.astype(array.dtype if array.dtype.kind == "f" else np.float32)  # a copy
    poisoned[(3,) + (0,) * (array.ndim - 1)] = np.nan if rule == "nan" else np.inf
    return poisoned


def d4rl_variant(good: Path, key: str, rule: str, folder: Path, twin: bool = False) -> Path:
    """A copy of the D4RL file `good` with `key` changed by `rule`; `twin`: the changed values stored in the
    good file's dtype (what an integer variant must load as)."""
    with h5py.File(good) as f:
        arrays, attrs = {k: f[k][()] for k in f}, dict(f.attrs)
    changed = derive(arrays[key], rule)
    arrays[key] = changed.astype(arrays[key].dtype) if twin else changed
    name = f"hopper_{key}_{rule}{'_twin' if twin else ''}.hdf5"  # the name tells the env
    return write_d4rl(folder / name, attrs, **{k: v for k, v in arrays.items() if v is not None})


def robomimic_variant(good: Path, array: str, rule: str, every_demo: bool, folder: Path, twin: bool = False) -> Path:
    """A copy of the robomimic file `good` with `array` of demo_2 (or of every demo) changed by `rule`."""
    path = folder / f"lift_{array.replace('/', '-')}_{rule}_{'all' if every_demo else 'one'}{'_twin' * twin}.hdf5"
    shutil.copy(good, path)
    with h5py.File(path, "r+") as f:
        for demo in list(f["data"]) if every_demo else ["demo_2"]:
            group = f["data"][demo]
            original = group[array][()]
            changed = derive(original, rule)
            del group[array]
            if changed is not None:
                group.create_dataset(array, data=changed.astype(original.dtype) if twin else changed)
    return path


def env_args_variants() -> dict:
    """name -> (the env_args attribute's new value (None: dropped), refused?): the attribute by the rules, and each
    part common.py reads of it (ROBOMIMIC_ENV_ARGS) dropped or of another type, and a task and a robot robosuite
    does not have."""
    good = LIFT_ENV_ARGS_JSON
    variants = {
        "drop": (None, True),
        "rank_up": (np.array([good.encode()]), True),
        "integer": (np.int64(7), True),
        "bytes": (np.bytes_(good.encode()), False),  # JSON as bytes is JSON
        "widen": (good + "}", True),
        "narrow": (good[:-1], True),
        "empty": ("", True),
        "nan": (np.float64("nan"), True),
        "inf": (np.float64("inf"), True),
    }

    def edited(key: str, value) -> str:
        args = json.loads(good)
        *parents, last = key.split("/")
        inner = args
        for part in parents:
            inner = inner[part]
        if value is None:
            del inner[last]
        else:
            inner[last] = value
        return json.dumps(args)

    for key, kind in common.ROBOMIMIC_ENV_ARGS.items():
        optional = isinstance(kind, tuple) and type(None) in kind
        if not optional:  # a part left out of the good file may stay out
            variants[f"drop {key}"] = (edited(key, None), True)
        other = "seven" if isinstance(kind, tuple) and int in kind else 7
        variants[f"retype {key}"] = (edited(key, other), True)
    variants["unknown task"] = (edited("env_name", "Liftt"), True)
    variants["unknown robot"] = (edited("env_kwargs/robots", ["Pandaa"]), True)
    variants["unknown controller"] = (edited("env_kwargs/controller_configs/type", "NOPE"), True)
    variants["unknown argument"] = (edited("env_kwargs/no_such_argument", 1), True)  # robosuite.make's TypeError
    return variants


ENV_ARGS = env_args_variants()


def env_args_variant(good: Path, variant: str, folder: Path) -> Path:
    path = folder / f"lift_env_args_{variant.replace(' ', '_').replace('/', '-')}.hdf5"
    shutil.copy(good, path)
    value, _ = ENV_ARGS[variant]
    with h5py.File(path, "r+") as f:
        del f["data"].attrs["env_args"]
        if value is not None:
            f["data"].attrs["env_args"] = value
    return path


def outcome(path: Path) -> common.OfflineDataset | str:
    """The dataset, loaded and its env made (checked against it), or the one-line message it was refused with."""
    try:
        data = common.load_dataset(str(path))
        data.make_env().close()
    except DatasetError as err:
        message = str(err)
        assert message and "\n" not in message, repr(message)
        return message
    return data


def assert_same(data: common.OfflineDataset, twin: common.OfflineDataset) -> None:
    for key in ("observations", "actions", "next_observations", "rewards", "terminals", "traj_starts", "traj_lengths"):
        got, expected = getattr(data, key), getattr(twin, key)
        assert got.dtype == expected.dtype and np.array_equal(got, expected), key
    np.testing.assert_array_equal(data.traj_returns, twin.traj_returns)


def check(variant: Path, refused: bool, names: str, twin) -> None:
    """The variant is refused with one line naming `names` (or, for an observation key refused where the env is
    made, the observations), or it loads as `twin()` does."""
    result = outcome(variant)
    if refused:
        assert isinstance(result, str), f"{variant.name} was accepted"
        named = names in result or (names in common.ROBOMIMIC_OBS_KEYS and "observation" in result)
        assert named, result
    else:
        assert not isinstance(result, str), result
        twin_data = outcome(twin())
        assert not isinstance(twin_data, str), twin_data
        assert_same(result, twin_data)


def by_rule(cases: list, targets: list) -> list:
    """The cases (target, rule[, in every demo]) as pytest params: in the fast tier each rule once, on the target
    that moves with it (the 7th next: 7 is prime to the numbers of targets), in every demo for every other rule;
    the rest in the full suite."""

    def fast(target, rule, *every_demo) -> bool:
        r = RULES.index(rule)
        return targets.index(target) == 7 * r % len(targets) and every_demo in ((), (r % 2 == 1,))

    return [pytest.param(*case, marks=() if fast(*case) else pytest.mark.slow) for case in cases]


# ---------------------------------------------------------------------------------------------
# In process: every variant
# ---------------------------------------------------------------------------------------------

D4RL_CASES = [(key, rule) for key in common.D4RL_KEYS for rule in RULES]


@pytest.mark.parametrize("key, rule", by_rule(D4RL_CASES, list(common.D4RL_KEYS)))
def test_d4rl_variant(key, rule, d4rl_file, tmp_path):
    variant = d4rl_variant(d4rl_file, key, rule, tmp_path)
    check(variant, rule != "integer", key, lambda: d4rl_variant(d4rl_file, key, rule, tmp_path, twin=True))


ROBOMIMIC_CASES = [(array, rule, every) for array in ROBOMIMIC_ARRAYS for rule in RULES for every in (False, True)]


@pytest.mark.parametrize("array, rule, every_demo", by_rule(ROBOMIMIC_CASES, ROBOMIMIC_ARRAYS))
def test_robomimic_variant(array, rule, every_demo, robomimic_file, tmp_path):
    variant = robomimic_variant(robomimic_file, array, rule, every_demo, tmp_path)
    refused = rule != "integer" or array in INTEGER_REFUSED
    twin = lambda: robomimic_variant(robomimic_file, array, rule, every_demo, tmp_path, twin=True)  # noqa: E731
    check(variant, refused, array.split("/")[-1], twin)


FAST_ENV_ARGS = {"widen", "unknown task", "retype env_kwargs/robots"}


@pytest.mark.parametrize(
    "variant", [pytest.param(v, marks=() if v in FAST_ENV_ARGS else pytest.mark.slow) for v in ENV_ARGS]
)
def test_robomimic_env_args_variant(variant, robomimic_file, tmp_path):
    path = env_args_variant(robomimic_file, variant, tmp_path)
    check(path, ENV_ARGS[variant][1], "env_args", lambda: robomimic_file)


def test_the_rules_make_every_variant(d4rl_file, robomimic_file, tmp_path):
    """Each rule changes what it says, so a variant that loads is not the good file again."""
    with h5py.File(robomimic_file) as f:
        good = {k: f["data/demo_2"][k][()] for k in ROBOMIMIC_ARRAYS}
    for array, rule, every_demo in ROBOMIMIC_CASES:
        path = robomimic_variant(robomimic_file, array, rule, every_demo, tmp_path)
        with h5py.File(path) as f:
            item = f["data/demo_2"].get(array)
            changed = None if item is None else item[()]
        if rule == "drop":
            assert changed is None
        else:
            assert (
                changed.shape != good[array].shape
                or changed.dtype != good[array].dtype
                or not (np.array_equal(changed, good[array]))
            ), (array, rule)
        path.unlink()
    assert len(D4RL_CASES) == 60 and len(ROBOMIMIC_CASES) == 220 and len(ENV_ARGS) == 22


def test_an_env_gymnasium_does_not_have_is_one_line(d4rl_file):
    data = common.load_dataset(str(d4rl_file), env="Hopper-v99")
    with pytest.raises(DatasetError, match=r"^gymnasium cannot make Hopper-v99 \(.*\): pass the right --env$"):
        data.make_env()


# ---------------------------------------------------------------------------------------------
# End to end: a sample through the scripts
# ---------------------------------------------------------------------------------------------

TINY = {
    "bc": ["--hidden-dim", "16", "--batch-size", "16"],
    "cql": ["--batch-size", "16", "--actor-hidden-dims", "16", "--critic-hidden-dims", "16"],
    "dt": ["--batch-size", "4", "--embed-dim", "16", "--num-layers", "1", "--context-len", "2"],
}
# (script, layout, array or env_args variant, rule, eval workers, refused?)
RUNS = [
    ("bc", "d4rl", "actions", "widen", 0, True),  # the env's action space
    ("cql", "d4rl", "rewards", "nan", 0, True),
    ("dt", "d4rl", "terminals", "bytes", 0, True),
    ("cql", "d4rl", "actions", "integer", 0, False),
    ("bc", "d4rl", "observations", "integer", 0, False),
    ("dt", "robomimic", "env_args", "unknown task", 1, True),  # refused in an evaluation worker
    ("bc", "robomimic", "env_args", "widen", 0, True),  # not JSON
    ("cql", "robomimic", "actions", "widen", 1, True),  # every demo: the env's action space, in a worker
    ("dt", "robomimic", "obs/object", "nan", 0, True),
    ("bc", "robomimic", "dones", "integer", 0, False),
]
FAST_RUNS = {RUNS[0], RUNS[4]}  # in process; the full suite runs every one in a new python


@pytest.mark.parametrize("script, layout, target, rule, workers, refused, runner", runner_params(RUNS, FAST_RUNS))
def test_a_script_refuses_a_bad_file_in_one_line_or_trains(
    script, layout, target, rule, workers, refused, runner, d4rl_file, robomimic_file, tmp_path
):
    if layout == "d4rl":
        path = d4rl_variant(d4rl_file, target, rule, tmp_path)
    elif target == "env_args":
        path = env_args_variant(robomimic_file, rule, tmp_path)
    else:
        path = robomimic_variant(robomimic_file, target, rule, True, tmp_path)
    run = tmp_path / "run"
    budget = ["--epochs", "1", "--steps-per-epoch", "2", "--eval-episodes", "1", "--final-eval-episodes", "1"]
    flags = ["--device", "cpu", "--eval-envs", 1, "--eval-workers", workers, "--run-dir", run, *budget, *TINY[script]]
    result = run_script(script, "--dataset", path, *flags, in_process=runner == "in_process")
    assert "Traceback" not in result.stderr, result.stderr[-3000:]
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    if refused:
        assert result.returncode == 1, result.stderr[-3000:]
        assert len(errors) == 1, result.stderr[-3000:]
        # the project's lines only: the data's count, then the error; none of robosuite's import warnings
        assert result.stderr.splitlines() == errors, result.stderr[-3000:]
        assert all(line.startswith(f"{path.stem}: ") for line in result.stdout.splitlines()), result.stdout
        assert not run.exists()
    else:
        assert result.returncode == 0 and not errors, result.stderr[-3000:]
        summary = json.loads((run / "summary.json").read_text())
        assert summary["num_transitions"] == len(common.load_dataset(str(path)).observations)


# ---------------------------------------------------------------------------------------------
# Minari: the same checks on each episode
# ---------------------------------------------------------------------------------------------

MINARI_ID = "test/hopper/bad-v0"
MINARI_ARRAYS = ("observations", "actions", "rewards", "terminations")


@pytest.fixture(scope="module")
def minari_dataset(tmp_path_factory):
    """A Minari dataset of 4 Hopper-v5 episodes of random actions (10 steps each), and its main_data.hdf5."""
    root = tmp_path_factory.mktemp("minari")
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    make_minari_hopper(MINARI_ID, 4, 10)
    files = list(root.rglob("main_data.hdf5"))
    assert len(files) == 1
    yield files[0]
    if old is None:
        del os.environ["MINARI_DATASETS_PATH"]
    else:
        os.environ["MINARI_DATASETS_PATH"] = old


MINARI_RULES = ("rank_up", "integer", "bytes", "widen", "narrow", "nan", "inf")  # minari itself reads the keys


@pytest.mark.parametrize(
    "array, rule", by_rule([(a, r) for a in MINARI_ARRAYS for r in MINARI_RULES], list(MINARI_ARRAYS))
)
def test_minari_episode_variant(array, rule, minari_dataset):
    good = minari_dataset.read_bytes()
    try:
        with h5py.File(minari_dataset, "r+") as f:
            group = f["episode_2"]
            changed = derive(group[array][()], rule)
            del group[array]
            group.create_dataset(array, data=changed)
        result = outcome(MINARI_ID)
    finally:
        minari_dataset.write_bytes(good)
    if rule == "integer":
        assert not isinstance(result, str), result
        assert result.num_trajectories == 4
    else:
        assert isinstance(result, str) and "episode 2" in result and array in result, result
