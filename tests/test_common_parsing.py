"""common.py's parsing and sparsification: D4RL and robomimic files to trajectories, the sparse
rewards, OfflineDataset.select, the one-line DatasetError of each kind of bad file, and the real
files in SHARED_DATASETS (tests/fixtures.py).

The datasets are made by stepping the real simulators (conftest.d4rl_file / robomimic_file) or
written by hand (tests/fixtures.py).
"""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest
from fixtures import (
    LIFT_ENV_ARGS_JSON,
    d4rl_arrays,
    lift_env_args,
    one_line,
    robomimic_demo,
    shared_dataset,
    write_d4rl,
    write_robomimic,
)

import common
from common import DatasetError

REPO = Path(common.__file__).resolve().parent

pytestmark = [
    # gymnasium warns that Hopper-v4 has a v5; D4RL's data matches v4's model, so v4 is deliberate
    pytest.mark.filterwarnings("ignore:.*is out of date:DeprecationWarning"),
    pytest.mark.usefixtures("isolated_cache"),  # conftest.py: no test touches the real D4RL cache
]


# ---------------------------------------------------------------------------------------------
# Parsing
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("flag_dtype", [bool, np.float32])
def test_d4rl_split_on_terminals_or_timeouts(tmp_path, flag_dtype):
    lengths = [5, 3, 7, 4, 1, 6]
    ends = ["terminal", "timeout", "both", "terminal", "timeout", None]
    arrays = d4rl_arrays(lengths, ends)
    raw_terminals = arrays["terminals"].copy()
    arrays["terminals"] = arrays["terminals"].astype(flag_dtype)
    arrays["timeouts"] = arrays["timeouts"].astype(flag_dtype)
    ds = common.load_dataset(str(write_d4rl(tmp_path / "hopper_edge.hdf5", **arrays)))
    np.testing.assert_array_equal(ds.traj_starts, [0, 5, 8, 15, 19, 20])
    np.testing.assert_array_equal(ds.traj_lengths, lengths)  # the trailing 6 steps are kept
    assert ds.traj_starts.dtype == ds.traj_lengths.dtype == np.int64
    np.testing.assert_array_equal(ds.terminals, raw_terminals)  # a timeout is not a terminal
    assert ds.terminals.dtype == bool
    for key in ("observations", "actions", "next_observations"):
        np.testing.assert_array_equal(getattr(ds, key), arrays[key])
        assert getattr(ds, key).dtype == np.float32
    assert (ds.obs_dim, ds.act_dim, ds.num_trajectories) == (11, 3, 6)


def test_d4rl_flag_on_last_row_adds_no_empty_trajectory(tmp_path):
    ds = common.load_dataset(
        str(write_d4rl(tmp_path / "hopper_a.hdf5", **d4rl_arrays([4, 6], ["terminal", "timeout"])))
    )
    np.testing.assert_array_equal(ds.traj_lengths, [4, 6])
    ds = common.load_dataset(str(write_d4rl(tmp_path / "hopper_b.hdf5", **d4rl_arrays([9], [None]))))
    np.testing.assert_array_equal(ds.traj_lengths, [9])


def test_d4rl_fixture_parses_like_its_flags(d4rl_file):
    with h5py.File(d4rl_file) as f:
        raw = {k: f[k][()] for k in f}
    ds = common.load_dataset(str(d4rl_file))
    assert (ds.name, ds.benchmark, ds.env_id) == ("hopper_tiny", "d4rl", "Hopper-v4")
    ends = raw["terminals"] | raw["timeouts"]
    assert raw["terminals"].sum() > 3 and raw["timeouts"].sum() > 3
    assert ds.num_trajectories == ends.sum() + 1  # plus the trailing partial one
    assert ds.traj_lengths[-1] == 40 and not ends[-1]
    assert ds.traj_lengths.sum() == len(raw["rewards"]) and 1000 <= len(raw["rewards"]) <= 3000
    for s, n in zip(ds.traj_starts, ds.traj_lengths):
        assert not ends[s : s + n - 1].any()
        # inside a trajectory, the next observation is the following row's observation
        np.testing.assert_array_equal(raw["next_observations"][s : s + n - 1], raw["observations"][s + 1 : s + n])
    np.testing.assert_allclose(
        ds.traj_returns,
        [raw["rewards"][s : s + n].sum(dtype=np.float64) for s, n in zip(ds.traj_starts, ds.traj_lengths)],
    )
    assert ds.traj_returns.max() > 5 * ds.traj_returns.min()  # the fixture has varied returns


def test_robomimic_demos_in_numeric_order(tmp_path):
    order = [0, 1, 2, 10, 11]
    demos = {}
    for index in [10, 2, 11, 0, 1]:  # written out of order; h5py lists them as 0, 1, 10, 11, 2
        demo = robomimic_demo(length=3 + index, seed=index)
        demo["actions"][:] = index
        demos[f"demo_{index}"] = demo
    ds = common.load_dataset(str(write_robomimic(tmp_path / "rm.hdf5", demos, LIFT_ENV_ARGS_JSON)))
    np.testing.assert_array_equal(ds.actions[ds.traj_starts, 0], order)
    np.testing.assert_array_equal(ds.traj_lengths, [3 + i for i in order])
    np.testing.assert_array_equal(ds.traj_starts, np.concatenate([[0], np.cumsum(ds.traj_lengths)[:-1]]))
    for start, index in zip(ds.traj_starts, order):
        np.testing.assert_array_equal(ds.observations[start, :3], demos[f"demo_{index}"]["obs"]["robot0_eef_pos"][0])


def test_robomimic_observation_concatenation_order(tmp_path):
    sizes = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2, "object": 10}
    demo = robomimic_demo(length=4)
    # written in reverse order, plus keys the parser must ignore
    demo["obs"] = {k: np.full((4, sizes[k]), i + 1, np.float32) for i, k in reversed(list(enumerate(sizes)))}
    demo["next_obs"] = {k: np.full((4, sizes[k]), i + 11, np.float32) for i, k in reversed(list(enumerate(sizes)))}
    demo["obs"]["robot0_joint_pos"] = np.full((4, 7), 99, np.float32)
    demo["next_obs"]["robot0_joint_pos"] = np.full((4, 7), 99, np.float32)
    ds = common.load_dataset(str(write_robomimic(tmp_path / "rm.hdf5", [demo], LIFT_ENV_ARGS_JSON)))
    expected = np.concatenate([np.full(n, i + 1) for i, n in enumerate(sizes.values())])
    assert ds.obs_dim == 19
    np.testing.assert_array_equal(ds.observations, np.tile(expected, (4, 1)))
    np.testing.assert_array_equal(ds.next_observations, np.tile(expected + 10, (4, 1)))


def test_robomimic_success_is_any_positive_reward(tmp_path):
    rewards = [[0, 0, 1, 0, 0], [0, 0, 0, 0, 0], [0, 0, 0, 0, 1], [0, 1, 1, 1, 0], [1, 0, 0, 0, 0, 0, 0]]
    demos = [robomimic_demo(len(r), seed=i, rewards=r) for i, r in enumerate(rewards)]
    ds = common.load_dataset(str(write_robomimic(tmp_path / "rm.hdf5", demos, LIFT_ENV_ARGS_JSON)))
    np.testing.assert_array_equal(ds.traj_returns, [1, 0, 1, 1, 1])
    last = ds.traj_starts + ds.traj_lengths - 1
    expected = np.zeros(len(ds.rewards))
    expected[last[[0, 2, 3, 4]]] = 1
    np.testing.assert_array_equal(ds.rewards, expected)  # sparse: 1 on the last step of successes only
    assert ds.rewards.dtype == np.float64
    np.testing.assert_array_equal(ds.terminals, np.concatenate(rewards).astype(bool))  # the file's dones


def test_robomimic_float64_and_states_accepted(tmp_path):
    demos = [robomimic_demo(6, seed=i, rewards=[0, 0, 0, 1, 0, 0][:6], dtype=np.float64) for i in range(3)]
    for demo in demos:
        demo["states"] = np.random.default_rng(0).standard_normal((6, 32))
    path = write_robomimic(tmp_path / "rm.hdf5", demos, LIFT_ENV_ARGS_JSON, mask=True)
    with h5py.File(path) as f:
        assert f["data/demo_0/obs/object"].dtype == np.float64 and "mask" in f
    ds = common.load_dataset(str(path))
    assert ds.observations.dtype == ds.actions.dtype == ds.next_observations.dtype == np.float32
    np.testing.assert_array_equal(ds.observations[:6, 9:], demos[0]["obs"]["object"].astype(np.float32))
    np.testing.assert_array_equal(ds.actions[6:12], demos[1]["actions"].astype(np.float32))
    np.testing.assert_array_equal(ds.traj_returns, [1, 1, 1])


def test_robomimic_fixture(robomimic_file):
    ds = common.load_dataset(str(robomimic_file))
    assert (ds.name, ds.benchmark, ds.env_id) == ("lift_tiny", "robomimic", "Lift")
    assert ds.env_args == lift_env_args()
    assert (ds.obs_dim, ds.act_dim) == (19, 7)
    np.testing.assert_array_equal(ds.traj_lengths, [15] * 6)
    np.testing.assert_array_equal(ds.traj_returns, [0, 1, 0, 1, 1, 1])
    with h5py.File(robomimic_file) as f:
        assert f["data"].attrs["total"] == 90
        for i in range(6):
            group = f[f"data/demo_{i}"]
            flat = np.concatenate([group["obs"][k][()] for k in common.ROBOMIMIC_OBS_KEYS], axis=1)
            np.testing.assert_array_equal(ds.observations[15 * i : 15 * (i + 1)], flat)
            np.testing.assert_array_equal(ds.terminals[15 * i : 15 * (i + 1)], group["dones"][()].astype(bool))
    assert not ds.rewards[ds.traj_starts[0] + 14] and ds.rewards[ds.traj_starts[1] + 14] == 1
    assert ds.rewards.sum() == 4


# ---------------------------------------------------------------------------------------------
# Sparsify
# ---------------------------------------------------------------------------------------------


def test_sparsify_keeps_each_trajectory_sum_exactly():
    rng = np.random.default_rng(1)
    lengths = rng.integers(1, 1000, 300)
    ends = np.zeros(lengths.sum(), dtype=bool)
    ends[np.cumsum(lengths) - 1] = True
    # float32 rewards of D4RL-like magnitude: their float64 sums are exact, in any order
    rewards = (rng.choice([-1, 1], lengths.sum()) * rng.uniform(0.01, 10, lengths.sum())).astype(np.float32)
    starts, got_lengths = common.trajectory_bounds(ends)
    np.testing.assert_array_equal(got_lengths, lengths)
    sparse = common.sparsify(rewards, starts, got_lengths)
    assert sparse.dtype == np.float64
    last = starts + got_lengths - 1
    for s, n in zip(starts, got_lengths):
        assert sparse[s + n - 1] == math.fsum(rewards[s : s + n].astype(np.float64))
    mask = np.ones(len(sparse), dtype=bool)
    mask[last] = False
    assert not sparse[mask].any()
    assert math.fsum(sparse) == math.fsum(rewards.astype(np.float64))


def test_sparsify_d4rl_file(d4rl_file):
    with h5py.File(d4rl_file) as f:
        rewards, terminals = f["rewards"][()], f["terminals"][()]
    ds = common.load_dataset(str(d4rl_file))
    last = ds.traj_starts + ds.traj_lengths - 1
    for s, n in zip(ds.traj_starts, ds.traj_lengths):
        assert ds.rewards[s + n - 1] == math.fsum(rewards[s : s + n].astype(np.float64))
        assert not ds.rewards[s : s + n - 1].any()
    np.testing.assert_array_equal(ds.traj_returns, ds.rewards[last])
    np.testing.assert_array_equal(ds.terminals, terminals)


def test_sparse_success_rewards():
    starts, lengths = np.array([0, 3, 5, 9]), np.array([3, 2, 4, 1])
    sparse = common.sparse_success_rewards(np.array([True, False, True, True]), starts, lengths, 10)
    np.testing.assert_array_equal(sparse, [0, 0, 1, 0, 0, 0, 0, 0, 1, 1])


# ---------------------------------------------------------------------------------------------
# OfflineDataset.select
# ---------------------------------------------------------------------------------------------


def test_select_keeps_exactly_the_selected_trajectories(d4rl_file):
    ds = common.load_dataset(str(d4rl_file))
    before = ds.observations.copy()
    keep = np.zeros(ds.num_trajectories, dtype=bool)
    keep[[0, 3, 4, ds.num_trajectories - 1]] = True
    sub = ds.select(keep)
    assert sub.num_trajectories == 4
    np.testing.assert_array_equal(sub.traj_lengths, ds.traj_lengths[keep])
    np.testing.assert_array_equal(sub.traj_starts, np.concatenate([[0], np.cumsum(sub.traj_lengths)[:-1]]))
    np.testing.assert_array_equal(sub.traj_returns, ds.traj_returns[keep])
    assert len(sub.observations) == sub.traj_lengths.sum()
    for j, i in enumerate(np.flatnonzero(keep)):
        a, b = (
            slice(sub.traj_starts[j], sub.traj_starts[j] + sub.traj_lengths[j]),
            slice(ds.traj_starts[i], ds.traj_starts[i] + ds.traj_lengths[i]),
        )
        for key in ("observations", "actions", "next_observations", "rewards", "terminals"):
            np.testing.assert_array_equal(getattr(sub, key)[a], getattr(ds, key)[b])
    assert (sub.env_id, sub.benchmark, sub.name) == (ds.env_id, ds.benchmark, ds.name)
    np.testing.assert_array_equal(ds.observations, before)  # the original is untouched

    everything = ds.select(np.ones(ds.num_trajectories, dtype=bool))
    for key in ("observations", "rewards", "traj_starts", "traj_lengths", "traj_returns"):
        np.testing.assert_array_equal(getattr(everything, key), getattr(ds, key))
    nothing = ds.select(np.zeros(ds.num_trajectories, dtype=bool))
    assert nothing.num_trajectories == 0 and len(nothing.observations) == 0


def test_select_robomimic_successes(robomimic_file):
    ds = common.load_dataset(str(robomimic_file))
    sub = ds.select(ds.traj_returns > 0)
    assert sub.num_trajectories == 4 and (sub.traj_returns == 1).all()
    assert sub.rewards.sum() == 4 and sub.env_args == ds.env_args
    np.testing.assert_array_equal(sub.observations[:15], ds.observations[15:30])


# ---------------------------------------------------------------------------------------------
# Bad input: each is a DatasetError with a one-line message
# ---------------------------------------------------------------------------------------------


def test_missing_path(tmp_path):
    for missing in (tmp_path / "nope.hdf5", tmp_path / "dir" / "nope"):
        with pytest.raises(DatasetError) as excinfo:
            common.load_dataset(str(missing))
        assert str(missing) in one_line(excinfo)


def test_not_an_hdf5_file(tmp_path):
    path = tmp_path / "hopper_text.hdf5"
    path.write_text("observations,actions\n1,2\n")
    with pytest.raises(DatasetError) as excinfo:
        common.load_dataset(str(path))
    assert "not a readable HDF5" in one_line(excinfo)


def test_truncated_file_by_path(d4rl_file, tmp_path):
    path = tmp_path / "hopper_cut.hdf5"
    path.write_bytes(d4rl_file.read_bytes()[: d4rl_file.stat().st_size * 2 // 3])
    with pytest.raises(DatasetError) as excinfo:
        common.load_dataset(str(path))
    one_line(excinfo)


def test_hdf5_of_neither_layout(tmp_path):
    path = write_d4rl(tmp_path / "hopper_x.hdf5", obs=np.zeros((3, 2)), acts=np.zeros((3, 1)))
    with pytest.raises(DatasetError) as excinfo:
        common.load_dataset(str(path))
    assert "neither" in one_line(excinfo)


def test_missing_d4rl_keys(tmp_path):
    arrays = d4rl_arrays([5], ["terminal"])
    del arrays["timeouts"], arrays["next_observations"]
    with pytest.raises(DatasetError) as excinfo:
        common.load_dataset(str(write_d4rl(tmp_path / "hopper_x.hdf5", **arrays)))
    message = one_line(excinfo)
    assert "timeouts" in message and "next_observations" in message


def test_inconsistent_d4rl_lengths(tmp_path):
    arrays = d4rl_arrays([5, 4], ["terminal", "timeout"])
    arrays["actions"] = arrays["actions"][:-1]
    with pytest.raises(DatasetError) as excinfo:
        common.load_dataset(str(write_d4rl(tmp_path / "hopper_x.hdf5", **arrays)))
    assert "different lengths" in one_line(excinfo)


def test_empty_d4rl_file(tmp_path):
    arrays = {k: v[:0] for k, v in d4rl_arrays([5], ["terminal"]).items()}
    with pytest.raises(DatasetError) as excinfo:
        common.load_dataset(str(write_d4rl(tmp_path / "hopper_x.hdf5", **arrays)))
    one_line(excinfo)


@pytest.mark.parametrize("key", ["observations", "actions", "next_observations", "rewards"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_d4rl_values(tmp_path, key, bad):
    arrays = d4rl_arrays([5, 4], ["terminal", "timeout"])
    arrays[key][6] = bad
    with pytest.raises(DatasetError) as excinfo:
        common.load_dataset(str(write_d4rl(tmp_path / "hopper_x.hdf5", **arrays)))
    message = one_line(excinfo)
    assert key in message and "row 6" in message


@pytest.mark.parametrize("where", ["obs", "next_obs", "actions"])
def test_non_finite_robomimic_values(tmp_path, where):
    demos = [robomimic_demo(5, seed=i) for i in range(2)]
    if where == "actions":
        demos[1]["actions"][2, 0] = np.nan
    else:
        demos[1][where]["object"][2, 4] = np.inf
    with pytest.raises(DatasetError) as excinfo:
        common.load_dataset(str(write_robomimic(tmp_path / "rm.hdf5", demos, LIFT_ENV_ARGS_JSON)))
    assert "row 7" in one_line(excinfo)


def test_robomimic_broken_files(tmp_path):
    good = [robomimic_demo(5, seed=i) for i in range(2)]
    cases = {"no env_args": (good, None), "no demos": ([], LIFT_ENV_ARGS_JSON)}
    no_key = [robomimic_demo(5, seed=i) for i in range(2)]
    del no_key[1]["obs"]["robot0_eef_quat"]
    cases["missing obs key"] = (no_key, LIFT_ENV_ARGS_JSON)
    no_dones = [robomimic_demo(5, seed=i) for i in range(2)]
    del no_dones[0]["dones"]
    cases["missing dones"] = (no_dones, LIFT_ENV_ARGS_JSON)
    ragged = [robomimic_demo(5, seed=i) for i in range(2)]
    ragged[1]["next_obs"]["object"] = ragged[1]["next_obs"]["object"][:4]
    cases["inconsistent lengths"] = (ragged, LIFT_ENV_ARGS_JSON)
    for label, (demos, env_args) in cases.items():
        path = write_robomimic(tmp_path / f"{label.replace(' ', '_')}.hdf5", demos, env_args)
        with pytest.raises(DatasetError) as excinfo:
            common.load_dataset(str(path))
        one_line(excinfo)


def test_robomimic_without_robosuite(robomimic_file):
    """With robosuite missing, a robomimic file still parses; asking for its env is a DatasetError."""
    script = textwrap.dedent(
        f"""
        import sys
        sys.modules["robosuite"] = None  # `import robosuite` now raises ImportError
        import common
        ds = common.load_dataset({str(robomimic_file)!r})
        print("parsed", ds.num_trajectories)
        try:
            ds.make_env()
        except common.DatasetError as err:
            print("DatasetError:", err)
        """
    )
    result = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "parsed 6" in result.stdout
    assert "DatasetError: robomimic datasets need robosuite: pip install robosuite==1.5.2" in result.stdout


# ---------------------------------------------------------------------------------------------
# Against reality: the datasets made in the real simulators (SHARED_DATASETS, see tests/fixtures.py)
# ---------------------------------------------------------------------------------------------

# file stem -> (transitions, trajectories, successes or None), as the README describes them
SHARED = {
    "hopper_medium_replay": (110_000, 930, None),
    "hopper_medium": (100_000, 127, None),
    "hopper_medium_expert": (200_000, 227, None),
    "lift_mg_like": (150_000, 1000, 340),
    "can_mg_like": (200_000, 1000, 333),
}


def test_a_missing_shared_dataset_skips_but_fails_under_ci(tmp_path, monkeypatch):
    import fixtures

    shared = tmp_path / "shared"
    monkeypatch.setattr(fixtures, "SHARED_DATASETS", shared / "datasets")
    (shared / "paper").mkdir(parents=True)  # a shared folder without datasets: nothing was moved
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.skip.Exception):
        shared_dataset("lift_mg_like")
    (shared / "renamed").mkdir()  # the datasets folder renamed
    (shared / "renamed" / "lift_mg_like.hdf5").touch()
    monkeypatch.delenv("CI")
    with pytest.raises(pytest.skip.Exception):  # outside CI: skipped
        shared_dataset("lift_mg_like")
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match="lift_mg_like.hdf5 is missing.*renamed"):
        shared_dataset("lift_mg_like")
    (shared / "renamed").rename(shared / "datasets")
    assert shared_dataset("lift_mg_like") == shared / "datasets" / "lift_mg_like.hdf5"
    with pytest.raises(pytest.fail.Exception):  # one file renamed inside the folder
        shared_dataset("can_mg_like")


def test_fixture_env_args_are_the_shared_files():
    path = shared_dataset("lift_mg_like")
    with h5py.File(path) as f:
        assert f["data"].attrs["env_args"] == LIFT_ENV_ARGS_JSON


@pytest.mark.parametrize(
    "stem",
    [pytest.param(s, marks=pytest.mark.slow) if SHARED[s][2] else s for s in SHARED],  # robosuite: slow
)
def test_shared_dataset_loads_and_its_env_steps(stem):
    path = shared_dataset(stem)
    transitions, trajectories, successes = SHARED[stem]
    ds = common.load_dataset(str(path))
    assert (len(ds.observations), ds.num_trajectories) == (transitions, trajectories)
    if successes is None:
        assert ds.benchmark == "d4rl" and ds.env_id == "Hopper-v4"
        with h5py.File(path) as f:
            if "mean_return" in f.attrs:  # what the maker reported, from the dense rewards
                np.testing.assert_allclose(ds.traj_returns.mean(), f.attrs["mean_return"], rtol=1e-6)
    else:
        assert ds.benchmark == "robomimic" and ds.traj_returns.sum() == ds.rewards.sum() == successes
    envs = ds.make_envs(1)  # checks the env's observations against the data
    try:
        obs = envs.reset([0])
        assert obs.shape == (1, ds.obs_dim)
        obs, rewards, done = envs.step(ds.actions[:1])
        assert np.isfinite(obs).all() and np.isfinite(rewards).all()
    finally:
        envs.close()
