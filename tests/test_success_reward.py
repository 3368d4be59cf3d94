"""Robomimic's success rule: a demo succeeds when a reward reaches the env's success reward, its
`reward_scale` (1 in robomimic's files), so a file written at another scale keeps its successes."""

import json
import shutil

import fbc
import h5py
import numpy as np
import pytest

import common


def rescaled_copy(source, path, scale, shaped=False):
    """`source` with every reward times `scale` and env_kwargs.reward_scale = scale, as robomimic's
    dataset_states_to_obs.py writes a file from an env made at that scale."""
    shutil.copy(source, path)
    with h5py.File(path, "r+") as f:
        env_args = json.loads(f["data"].attrs["env_args"])
        env_args["env_kwargs"]["reward_scale"] = scale
        f["data"].attrs["env_args"] = json.dumps(env_args)
        for demo in f["data"].values():
            rewards = demo["rewards"][()] * scale
            del demo["rewards"]
            demo.create_dataset("rewards", data=rewards)
    return path


@pytest.mark.parametrize("fixture", ["robomimic_file", "robomimic_dense_file"])
def test_a_success_reward_of_half_keeps_the_files_successes(fixture, request, tmp_path):
    source = request.getfixturevalue(fixture)
    half = rescaled_copy(source, tmp_path / "lift_half.hdf5", 0.5)
    original = common.load_dataset(str(source))
    rescaled = common.load_dataset(str(half))
    assert original.traj_returns.sum() == 4  # the fixture's demos 1, 3, 4, 5
    np.testing.assert_array_equal(rescaled.traj_returns, original.traj_returns)
    np.testing.assert_array_equal(rescaled.rewards, original.rewards)  # sparse: 1 at a success's end
    # FBC/FDT keep the same demos: their filter is the data's successes
    np.testing.assert_array_equal(fbc.keep_best_trajectories(rescaled, fbc.Args.top_percent), original.traj_returns > 0)


def test_shaped_rewards_below_the_success_reward_are_no_success(robomimic_dense_file, tmp_path):
    """A dense file's shaped rewards are > 0 on most steps; only the success reward counts."""
    with h5py.File(robomimic_dense_file, "r") as f:
        assert all((demo["rewards"][()] > 0).any() for demo in f["data"].values())
    data = common.load_dataset(str(robomimic_dense_file), reward="dense")
    assert 0 < data.traj_returns.sum() < data.num_trajectories


def test_dense_mode_refuses_a_sparse_file_at_any_scale(robomimic_file, tmp_path):
    half = rescaled_copy(robomimic_file, tmp_path / "lift_half.hdf5", 0.5)
    with pytest.raises(common.DatasetError, match=r"every reward is 0 or 0.5, a sparse file"):
        common.load_dataset(str(half), reward="dense")
