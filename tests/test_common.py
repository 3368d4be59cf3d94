"""Offline tests of common.py: registry, download, parse, sparsify, select, envs, score, bad input.

Nothing here reaches the internet: downloads go to a local HTTP server (conftest.http_server),
datasets are made by stepping the real simulators (conftest.d4rl_file / robomimic_file) or written
by hand (tests/fixtures.py). The last section checks the real files in SHARED_DATASETS (tests/fixtures.py).
"""

from __future__ import annotations

import json
import math
import shutil
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest
from fixtures import (
    LIFT_ENV_ARGS_JSON,
    d4rl_arrays,
    lift_env_args,
    robomimic_demo,
    shared_dataset,
    write_d4rl,
    write_robomimic,
)

import common
from common import DatasetError

REPO = Path(common.__file__).resolve().parent

# gymnasium warns that Hopper-v4 has a v5; D4RL's data matches v4's model, so v4 is deliberate
pytestmark = pytest.mark.filterwarnings("ignore:.*is out of date:DeprecationWarning")


@pytest.fixture(autouse=True)
def _isolated(tmp_path, monkeypatch):
    """No test may touch the user's real D4RL cache or go through an environment proxy."""
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path / "d4rl_cache"))
    monkeypatch.setenv("no_proxy", "127.0.0.1,localhost")
    monkeypatch.setenv("NO_PROXY", "127.0.0.1,localhost")


def one_line(excinfo) -> str:
    message = str(excinfo.value)
    assert message and "\n" not in message, repr(message)
    return message


def closed_port_url(path: str = "x.hdf5") -> str:
    """A URL on 127.0.0.1 where nothing listens: connecting is refused, like a machine without network."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"http://127.0.0.1:{port}/{path}"


def payload(n: int = 300_000, seed: int = 0) -> bytes:
    return np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8).tobytes()


# ---------------------------------------------------------------------------------------------
# Registry
# ---------------------------------------------------------------------------------------------

D4RL_BASE = "http://rail.eecs.berkeley.edu/datasets/offline_rl/gym_mujoco_v2"
D4RL_FILES = {
    f"{env}-{split}": f"{env}_{split.replace('-', '_')}-v2.hdf5"
    for env in ("halfcheetah", "hopper", "walker2d")
    for split in ("medium", "medium-replay", "medium-expert")
}


def test_registry_lists_the_papers_datasets():
    assert len(D4RL_FILES) == 9
    assert set(common.DATASETS) == set(D4RL_FILES) | {"lift-mg", "can-mg", "lift-mg-dense", "can-mg-dense"}


@pytest.mark.parametrize("suffix", ["", "-v2"])
@pytest.mark.parametrize("name", sorted(D4RL_FILES))
def test_d4rl_name_to_url_and_cache_file(name, suffix, tmp_path, monkeypatch):
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path / "mine"))
    assert common.canonical_name(name + suffix) == name
    assert common.dataset_url(name + suffix) == f"{D4RL_BASE}/{D4RL_FILES[name]}"
    assert common.cache_path(name + suffix) == tmp_path / "mine" / D4RL_FILES[name]


def test_d4rl_literal_url_and_case():
    expected = "http://rail.eecs.berkeley.edu/datasets/offline_rl/gym_mujoco_v2/hopper_medium_replay-v2.hdf5"
    assert common.dataset_url("hopper-medium-replay-v2") == expected
    assert common.dataset_url("Hopper-Medium-Replay-v2") == expected
    assert common.cache_path("hopper-medium-replay").name == "hopper_medium_replay-v2.hdf5"


def test_cache_dir_default_and_override(tmp_path, monkeypatch):
    monkeypatch.delenv("D4RL_DATASET_DIR")
    monkeypatch.setenv("HOME", str(tmp_path))
    assert common.cache_dir() == tmp_path / ".d4rl" / "datasets"
    assert common.cache_path("walker2d-medium") == tmp_path / ".d4rl" / "datasets" / "walker2d_medium-v2.hdf5"
    monkeypatch.setenv("D4RL_DATASET_DIR", "~/elsewhere")
    assert common.cache_dir() == tmp_path / "elsewhere"


@pytest.mark.parametrize("name,task", [("lift-mg", "lift"), ("can-mg", "can")])
def test_robomimic_name_to_url_and_cache_file(name, task, tmp_path, monkeypatch):
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path))
    assert common.dataset_url(name) == (
        f"https://huggingface.co/datasets/robomimic/robomimic_datasets/resolve/main/v1.5/{task}/mg/low_dim_sparse_v15.hdf5"
    )
    assert common.cache_path(name) == tmp_path / f"robomimic_{task}_mg_low_dim_sparse_v15.hdf5"
    assert common.ROBOMIMIC_SETS[name][1] == {"lift": "Lift", "can": "PickPlaceCan"}[task]


@pytest.mark.parametrize("name", ["hopper-expert", "antmaze-umaze-v2", "lift-ph", "hopper-medium-v0", ""])
def test_unknown_name_lists_valid_names(name):
    for call in (common.dataset_url, common.cache_path, common.load_dataset):
        with pytest.raises(DatasetError) as excinfo:
            call(name)
        message = one_line(excinfo)
        assert all(valid in message for valid in common.DATASETS)


# ---------------------------------------------------------------------------------------------
# Download against the local server
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("chunk_bytes", [4096, 1 << 20])
def test_download_full_transfer(http_server, tmp_path, chunk_bytes):
    data = payload()
    http_server.put("files/a.hdf5", data)
    target = tmp_path / "deep" / "dir" / "a.hdf5"
    assert common.download(http_server.url("files/a.hdf5"), target, chunk_bytes=chunk_bytes) == target
    assert target.read_bytes() == data
    assert not target.with_name("a.hdf5.part").exists()
    assert [r["range"] for r in http_server.requests] == [None]


@pytest.mark.parametrize("chunk_bytes", [4096, 1 << 20])
def test_download_resumes_after_dropped_connections(http_server, tmp_path, chunk_bytes):
    data = payload()
    http_server.put("a.hdf5", data)
    url, target = http_server.url("a.hdf5"), tmp_path / "a.hdf5"
    part = tmp_path / "a.hdf5.part"

    http_server.set_mode("drop", drop_after=100_000)
    with pytest.raises(DatasetError) as excinfo:
        common.download(url, target, chunk_bytes=chunk_bytes)
    message = one_line(excinfo)
    assert url in message and str(part) in message
    assert not target.exists()
    assert part.read_bytes() == data[:100_000]

    http_server.set_mode("drop", drop_after=50_000)  # the second try is cut too
    with pytest.raises(DatasetError):
        common.download(url, target, chunk_bytes=chunk_bytes)
    assert not target.exists()
    assert part.read_bytes() == data[:150_000]

    http_server.set_mode("normal")
    common.download(url, target, chunk_bytes=chunk_bytes)
    assert target.read_bytes() == data
    assert not part.exists()
    assert [r["range"] for r in http_server.requests] == [None, "bytes=100000-", "bytes=150000-"]


def test_download_read_timeout_keeps_partial_for_resume(http_server, tmp_path):
    data = payload()
    http_server.put("a.hdf5", data)
    url, target, part = http_server.url("a.hdf5"), tmp_path / "a.hdf5", tmp_path / "a.hdf5.part"
    http_server.set_mode("stall", drop_after=100_000)  # the server goes silent mid-body
    with pytest.raises(DatasetError) as excinfo:
        common.download(url, target, chunk_bytes=4096, timeout_s=0.3)
    message = one_line(excinfo)
    kept = part.read_bytes()
    assert "TimeoutError" in message and f"at {len(kept)} bytes" in message and str(part) in message
    assert 90_000 < len(kept) <= 100_000 and kept == data[: len(kept)]  # whole chunks only
    assert not target.exists()

    http_server.set_mode("normal")
    common.download(url, target, chunk_bytes=4096)
    assert target.read_bytes() == data and not part.exists()
    assert http_server.requests[-1]["range"] == f"bytes={len(kept)}-"


def test_download_restarts_when_server_ignores_range(http_server, tmp_path):
    data = payload()
    http_server.put("a.hdf5", data)
    target = tmp_path / "a.hdf5"
    (tmp_path / "a.hdf5.part").write_bytes(b"\xff" * 70_000)  # not a prefix of the file: must be discarded
    http_server.set_mode("ignore_range")
    common.download(http_server.url("a.hdf5"), target)
    assert target.read_bytes() == data
    assert not (tmp_path / "a.hdf5.part").exists()
    assert http_server.requests[0]["range"] == "bytes=70000-"


def test_download_completes_an_already_complete_part(http_server, tmp_path):
    data = payload()
    http_server.put("a.hdf5", data)
    target = tmp_path / "a.hdf5"
    (tmp_path / "a.hdf5.part").write_bytes(data)
    common.download(http_server.url("a.hdf5"), target)  # the server answers 416
    assert target.read_bytes() == data
    assert not (tmp_path / "a.hdf5.part").exists()


@pytest.mark.parametrize("mode,code", [("404", 404), ("500", 500)])
def test_download_http_error(http_server, tmp_path, mode, code):
    http_server.put("a.hdf5", payload())
    http_server.set_mode(mode)
    url, target = http_server.url("a.hdf5"), tmp_path / "a.hdf5"
    with pytest.raises(DatasetError) as excinfo:
        common.download(url, target)
    message = one_line(excinfo)
    assert str(code) in message and url in message and str(target) in message
    assert not target.exists()
    assert not (tmp_path / "a.hdf5.part").exists()


def test_download_missing_file_is_404(http_server, tmp_path):
    with pytest.raises(DatasetError) as excinfo:
        common.download(http_server.url("nothing/here.hdf5"), tmp_path / "a.hdf5")
    assert "404" in one_line(excinfo)
    assert not (tmp_path / "a.hdf5").exists()


def test_download_server_error_keeps_partial_for_resume(http_server, tmp_path):
    data = payload()
    http_server.put("a.hdf5", data)
    part = tmp_path / "a.hdf5.part"
    part.write_bytes(data[:1234])
    http_server.set_mode("500")
    with pytest.raises(DatasetError):
        common.download(http_server.url("a.hdf5"), tmp_path / "a.hdf5")
    assert part.read_bytes() == data[:1234]
    http_server.set_mode("normal")
    common.download(http_server.url("a.hdf5"), tmp_path / "a.hdf5")
    assert (tmp_path / "a.hdf5").read_bytes() == data
    assert http_server.requests[-1]["range"] == "bytes=1234-"


def test_download_without_network(tmp_path):
    url, target = closed_port_url(), tmp_path / "a.hdf5"
    with pytest.raises(DatasetError) as excinfo:
        common.download(url, target, timeout_s=5)
    message = one_line(excinfo)
    assert url in message and str(target) in message
    assert not target.exists()


def _serve_d4rl(http_server, monkeypatch, content: bytes, file_name: str):
    monkeypatch.setattr(common, "D4RL_URL", http_server.url("d4rl/gym_mujoco_v2"))
    http_server.put(f"d4rl/gym_mujoco_v2/{file_name}", content)


def test_load_d4rl_by_name_downloads_into_cache_once(http_server, d4rl_file, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    monkeypatch.setenv("D4RL_DATASET_DIR", str(cache))
    _serve_d4rl(http_server, monkeypatch, d4rl_file.read_bytes(), "hopper_medium_replay-v2.hdf5")
    ds = common.load_dataset("hopper-medium-replay-v2")
    assert (cache / "hopper_medium_replay-v2.hdf5").read_bytes() == d4rl_file.read_bytes()
    assert (ds.name, ds.benchmark, ds.env_id) == ("hopper-medium-replay", "d4rl", "Hopper-v4")
    local = common.load_dataset(str(d4rl_file))
    for key in ("observations", "actions", "rewards", "terminals", "traj_starts", "traj_lengths"):
        np.testing.assert_array_equal(getattr(ds, key), getattr(local, key))
    assert len(http_server.requests) == 1
    common.load_dataset("hopper-medium-replay")  # cached: no second request
    assert common.fetch("hopper-medium-replay") == cache / "hopper_medium_replay-v2.hdf5"
    assert len(http_server.requests) == 1


def test_load_robomimic_by_name(http_server, robomimic_file, tmp_path, monkeypatch):
    monkeypatch.setattr(common, "ROBOMIMIC_URL", http_server.url("rm/v1.5"))
    http_server.put("rm/v1.5/lift/mg/low_dim_sparse_v15.hdf5", robomimic_file.read_bytes())
    ds = common.load_dataset("lift-mg")
    assert (ds.name, ds.benchmark, ds.env_id) == ("lift-mg", "robomimic", "Lift")
    assert (tmp_path / "d4rl_cache" / "robomimic_lift_mg_low_dim_sparse_v15.hdf5").is_file()
    assert ds.num_trajectories == 6


def test_load_by_name_resumes_after_drop(http_server, d4rl_file, tmp_path, monkeypatch):
    _serve_d4rl(http_server, monkeypatch, d4rl_file.read_bytes(), "walker2d_medium-v2.hdf5")
    http_server.set_mode("drop", drop_after=d4rl_file.stat().st_size // 3)
    with pytest.raises(DatasetError):
        common.load_dataset("walker2d-medium")
    assert not common.cache_path("walker2d-medium").exists()
    http_server.set_mode("normal")
    ds = common.load_dataset("walker2d-medium", env="hopper")  # the data is Hopper's, whatever the name
    assert common.cache_path("walker2d-medium").read_bytes() == d4rl_file.read_bytes()
    assert ds.num_trajectories == 17
    assert http_server.requests[-1]["range"] == f"bytes={d4rl_file.stat().st_size // 3}-"


@pytest.mark.parametrize("corruption", ["html", "truncated"])
def test_invalid_download_is_rejected_and_deleted(http_server, d4rl_file, monkeypatch, corruption):
    content = {
        "html": b"<html><body>Access denied</body></html>\n" * 50,
        "truncated": d4rl_file.read_bytes()[: d4rl_file.stat().st_size // 2],
    }[corruption]
    _serve_d4rl(http_server, monkeypatch, content, "hopper_medium-v2.hdf5")
    with pytest.raises(DatasetError) as excinfo:
        common.load_dataset("hopper-medium")
    assert "deleted" in one_line(excinfo)
    path = common.cache_path("hopper-medium")
    assert not path.exists() and not path.with_name(path.name + ".part").exists()


def test_load_by_name_without_network(monkeypatch):
    url = closed_port_url("gym_mujoco_v2")
    monkeypatch.setattr(common, "D4RL_URL", url)
    with pytest.raises(DatasetError) as excinfo:
        common.load_dataset("halfcheetah-medium-expert-v2")
    message = one_line(excinfo)
    assert f"{url}/halfcheetah_medium_expert-v2.hdf5" in message
    assert str(common.cache_path("halfcheetah-medium-expert")) in message


def test_truncated_cached_file_is_reported(d4rl_file, monkeypatch):
    monkeypatch.setattr(common, "D4RL_URL", closed_port_url())  # must not try to download
    path = common.cache_path("hopper-medium-expert")
    path.parent.mkdir(parents=True)
    path.write_bytes(d4rl_file.read_bytes()[:5000])
    with pytest.raises(DatasetError) as excinfo:
        common.load_dataset("hopper-medium-expert")
    message = one_line(excinfo)
    assert str(path) in message and "delete it" in message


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
# Evaluation envs
# ---------------------------------------------------------------------------------------------


def test_d4rl_env_is_created_and_steps(d4rl_file):
    ds = common.load_dataset(str(d4rl_file))
    envs = ds.make_envs(2)
    try:
        assert envs.envs[0].spec.id == "Hopper-v4" and envs.envs[0].spec.max_episode_steps == 1000
        obs = envs.reset([0, 1])
        assert obs.shape == (2, 11)
        obs2, rewards, done = envs.step(ds.actions[:2])
        assert obs2.shape == (2, 11) and np.isfinite(obs2).all()
        assert (rewards > 0).all() and not done.any()  # the hopper's healthy reward
    finally:
        envs.close()


def test_d4rl_env_observation_dim_mismatch(d4rl_file, tmp_path):
    ds = common.load_dataset(str(d4rl_file), env="walker2d")
    assert ds.env_id == "Walker2d-v4"
    with pytest.raises(DatasetError) as excinfo:
        ds.make_env()
    message = one_line(excinfo)
    assert "17" in message and "11" in message
    assert ds.make_env(check=False).observation_space.shape == (17,)
    small = write_d4rl(tmp_path / "hopper_small.hdf5", **d4rl_arrays([5], ["terminal"], obs_dim=7))
    with pytest.raises(DatasetError):
        common.load_dataset(str(small)).make_envs(1)


def test_d4rl_env_from_name_attr_or_override(tmp_path):
    arrays = d4rl_arrays([5], ["terminal"])
    anonymous = write_d4rl(tmp_path / "data.hdf5", **arrays)
    with pytest.raises(DatasetError) as excinfo:
        common.load_dataset(str(anonymous))
    assert "--env" in one_line(excinfo)
    assert common.load_dataset(str(anonymous), env="hopper").env_id == "Hopper-v4"
    assert common.load_dataset(str(anonymous), env="Hopper-v5").env_id == "Hopper-v5"
    assert common.load_dataset(str(anonymous), env="walker2d").env_id == "Walker2d-v4"
    tagged = write_d4rl(tmp_path / "other.hdf5", attrs={"env": "HalfCheetah-v4"}, **arrays)
    assert common.load_dataset(str(tagged)).env_id == "HalfCheetah-v4"
    for stem in ("walker2d_medium-v2", "walker2d-medium-v2", "Walker2d"):
        named = write_d4rl(tmp_path / f"{stem}.hdf5", attrs={"env": "HalfCheetah-v4"}, **arrays)
        assert common.load_dataset(str(named)).env_id == "Walker2d-v4"  # the name wins over the attr


def test_robomimic_env_is_created_and_steps(robomimic_file):
    ds = common.load_dataset(str(robomimic_file))
    envs = ds.make_envs(1, workers=0)
    try:
        robosuite_env = envs.envs[0].env
        assert type(robosuite_env).__name__ == "Lift"
        assert envs.envs[0].action_space.shape == (7,)
        obs = envs.reset([0])
        assert obs.shape == (1, 19)
        # the fixture's demo 0 was recorded from reset(seed=0): same seed, same first observation
        np.testing.assert_allclose(obs[0], ds.observations[0], atol=1e-6)
        obs2, rewards, done = envs.step(ds.actions[:1])
        np.testing.assert_allclose(obs2[0], ds.next_observations[0], atol=1e-4)
        assert rewards[0] == 0 and not done[0] and not envs.successes[0]
    finally:
        envs.close()


def _rewrite_object(src: Path, dst: Path, change) -> Path:
    shutil.copy(src, dst)
    with h5py.File(dst, "r+") as f:
        for demo in f["data"]:
            for part in ("obs", "next_obs"):
                group = f["data"][demo][part]
                obj = change(group["object"][()])
                del group["object"]
                group.create_dataset("object", data=obj)
    return dst


def test_robomimic_object_layout_of_robosuite_14_is_rejected(robomimic_file, tmp_path):
    def flip(obj):  # robosuite 1.4 stored the eef-to-object vector, 1.5 stores object minus eef
        obj = obj.copy()
        obj[:, 7:10] *= -1
        return obj

    ds = common.load_dataset(str(_rewrite_object(robomimic_file, tmp_path / "lift_flipped.hdf5", flip)))
    with pytest.raises(DatasetError) as excinfo:
        ds.make_env()
    assert "robosuite 1.5" in one_line(excinfo)


def test_robomimic_observation_dim_mismatch(robomimic_file, tmp_path):
    ds = common.load_dataset(str(_rewrite_object(robomimic_file, tmp_path / "lift_short.hdf5", lambda o: o[:, :9])))
    assert ds.obs_dim == 18
    with pytest.raises(DatasetError) as excinfo:
        ds.make_env()
    message = one_line(excinfo)
    assert "19" in message and "18" in message


def _play(envs, seeds, actions):
    rows = [envs.reset(seeds).copy()]
    for a in actions:
        rows.append(envs.step(a)[0].copy())
    return np.stack(rows), envs.returns.copy()


def test_batched_envs_same_seeds_same_episodes_d4rl(d4rl_file):
    ds = common.load_dataset(str(d4rl_file))
    actions = np.random.default_rng(0).uniform(-1, 1, (40, 3, 3))
    first, second = ds.make_envs(3), ds.make_envs(3)
    obs_a, ret_a = _play(first, [5, 6, 5], actions)
    obs_b, ret_b = _play(second, [5, 6, 5], actions)
    np.testing.assert_array_equal(obs_a, obs_b)
    np.testing.assert_array_equal(ret_a, ret_b)
    assert not np.array_equal(obs_a[0, 0], obs_a[0, 1])  # different seeds, different starts
    np.testing.assert_array_equal(obs_a[0, 0], obs_a[0, 2])  # same seed, same start
    obs_c, _ = _play(first, [5, 6, 5], actions)  # the same envs, reset again
    np.testing.assert_array_equal(obs_a, obs_c)
    first.close(), second.close()


def test_batched_envs_stop_stepping_finished_episodes():
    envs = common.BatchedEnvs([gym.make("Hopper-v4", max_episode_steps=n) for n in (3, 5, 7)])
    obs = envs.reset([0, 1])  # fewer seeds than envs: only the first two play
    assert obs.shape == (2, 11)
    history = []
    for _ in range(5):
        obs, rewards, done = envs.step(np.zeros((2, 3)))
        history.append((obs.copy(), rewards.copy(), done.copy()))
    assert [h[2].tolist() for h in history] == [
        [False, False],
        [False, False],
        [True, False],
        [True, False],
        [True, True],
    ]
    for obs, rewards, _ in history[3:]:
        np.testing.assert_array_equal(obs[0], history[2][0][0])  # frozen after its end
        assert rewards[0] == 0
    np.testing.assert_allclose(envs.returns[0], sum(h[1][0] for h in history[:3]))
    np.testing.assert_allclose(envs.returns[1], sum(h[1][1] for h in history))
    envs.close()


def test_batched_envs_same_seeds_same_episodes_robomimic(robomimic_file):
    ds = common.load_dataset(str(robomimic_file))
    envs = ds.make_envs(1)
    actions = np.random.default_rng(0).uniform(-1, 1, (8, 1, 7))
    obs_a, _ = _play(envs, [3], actions)
    obs_b, _ = _play(envs, [4], actions)
    obs_c, _ = _play(envs, [3], actions)
    np.testing.assert_array_equal(obs_a, obs_c)
    assert not np.allclose(obs_a[0], obs_b[0])  # another seed places the cube elsewhere
    envs.close()


def _play_policy(envs, seeds, steps, act_dim, seed=0):
    """Roll out a fixed random linear policy (actions depend on the observations, so a difference
    anywhere shows up later): every observation, reward, done and success of every step."""
    rng = np.random.default_rng(seed)
    obs = envs.reset(seeds)
    weights = rng.standard_normal((obs.shape[1], act_dim)) * 0.3
    trail = [obs.copy()]
    for _ in range(steps):
        obs, rewards, done = envs.step(np.tanh(obs @ weights))
        trail.append(np.concatenate([obs, rewards[:, None], done[:, None]], axis=1))
    return trail, envs.returns.copy(), envs.successes.copy()


@pytest.mark.parametrize("layout", ["d4rl", "robomimic"])
def test_eval_workers_play_the_same_episodes_as_this_process(layout, d4rl_file, robomimic_file):
    """Envs stepped in 2 worker processes (env i in worker i % 2) give the same episodes as in this
    process, for a full round and for a round with fewer seeds than envs."""
    ds = common.load_dataset(str(d4rl_file if layout == "d4rl" else robomimic_file))
    num_envs, steps = (5, 120) if layout == "d4rl" else (3, 25)
    here, there = ds.make_envs(num_envs, workers=0), ds.make_envs(num_envs, workers=2)
    try:
        assert len(there.workers) == 2 and not there.envs and there.action_space == here.action_space
        for seeds in (list(range(20, 20 + num_envs)), [7, 3]):
            trail_a, returns_a, successes_a = _play_policy(here, seeds, steps, ds.act_dim)
            trail_b, returns_b, successes_b = _play_policy(there, seeds, steps, ds.act_dim)
            for a, b in zip(trail_a, trail_b):
                np.testing.assert_array_equal(a, b)
            np.testing.assert_array_equal(returns_a, returns_b)
            np.testing.assert_array_equal(successes_a, successes_b)
            assert len({tuple(row) for row in trail_a[1][:, :3]}) == len(seeds)  # the seeds differ
        if layout == "d4rl":
            assert trail_a[-1][:, -1].any()  # some hoppers fell: ended envs were frozen on both sides
    finally:
        here.close(), there.close()


def test_eval_workers_default_per_benchmark(d4rl_file, robomimic_file, monkeypatch):
    monkeypatch.setattr(common.os, "sched_getaffinity", lambda pid: {0, 1, 2})
    assert common.default_eval_workers("robomimic") == 3 and common.default_eval_workers("d4rl") == 0
    hopper = common.load_dataset(str(d4rl_file)).make_envs(2)
    assert not hopper.workers and len(hopper.envs) == 2
    hopper.close()
    lift = common.load_dataset(str(robomimic_file)).make_envs(2)  # no more workers than envs
    assert len(lift.workers) == 2
    lift.close()
    assert all(not process.is_alive() for _, process in lift.workers) and not lift.workers


def test_a_dead_eval_worker_is_a_clear_error(d4rl_file):
    import os
    import signal
    import time

    ds = common.load_dataset(str(d4rl_file))
    envs = ds.make_envs(4, workers=2)
    envs.reset([0, 1, 2, 3])
    process = envs.workers[1][1]
    os.kill(process.pid, signal.SIGKILL)
    start = time.perf_counter()
    with pytest.raises(DatasetError) as excinfo:
        envs.step(np.zeros((4, 3)))
    assert time.perf_counter() - start < 10
    assert one_line(excinfo) == (
        "evaluation worker 1 of Hopper-v4 (envs [1, 3]) died (exit code -9); "
        "--eval-workers 0 steps the envs in this process"
    )
    assert not envs.workers and not process.is_alive()


def test_an_error_in_an_eval_worker_names_it(d4rl_file):
    import functools

    make_env = functools.partial(common._make_batch_env, "d4rl", "NoSuchEnv-v0", None, np.zeros((1, 11)), False)
    with pytest.raises(DatasetError) as excinfo:
        common.BatchedEnvs.in_workers(make_env, 3, 2, "NoSuchEnv-v0")
    assert one_line(excinfo).startswith("evaluation worker 0 of NoSuchEnv-v0 (envs [0, 2]) NameNotFound: ")
    # the data check of env 0 runs in its worker and its own message arrives as it is
    wrong = common.load_dataset(str(d4rl_file), env="walker2d")
    with pytest.raises(DatasetError, match="Walker2d-v4 observations have 17 dims but the data has 11"):
        wrong.make_envs(2, workers=2)


# ---------------------------------------------------------------------------------------------
# Score
# ---------------------------------------------------------------------------------------------


def test_d4rl_normalized_score_reference_returns():
    np.testing.assert_allclose(common.normalized_score("Hopper-v4", [-20.272305, 3234.3]), [0, 100])
    np.testing.assert_allclose(common.normalized_score("Hopper-v5", [(3234.3 - 20.272305) / 2]), [50])
    np.testing.assert_allclose(common.normalized_score("HalfCheetah-v4", [-280.178953, 12135.0]), [0, 100])
    np.testing.assert_allclose(common.normalized_score("Walker2d-v4", [1.629008, 4592.3]), [0, 100])


def test_dataset_score(d4rl_file, robomimic_file):
    d4rl = common.load_dataset(str(d4rl_file))
    np.testing.assert_allclose(d4rl.score(np.array([-20.272305, 3234.3]), np.array([True, False])), [0, 100])
    rm = common.load_dataset(str(robomimic_file))
    score = rm.score(np.array([0.0, 3.0, 1.0]), np.array([False, True, True]))
    np.testing.assert_array_equal(score, [0, 1, 1])
    assert score.dtype == np.float64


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


@pytest.mark.parametrize("stem", list(SHARED))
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


def test_a_download_is_validated_before_it_gets_its_final_name(http_server, monkeypatch):
    """Stopped right after the transfer (here: inside validation), a complete but invalid file is
    nowhere a later run would trust it: the final name does not exist."""
    _serve_d4rl(http_server, monkeypatch, b"<html><body>Access denied</body></html>\n" * 50, "hopper_medium-v2.hdf5")
    path = common.cache_path("hopper-medium")

    def killed_while_validating(file):
        assert file.name.endswith(".part") and not path.exists()  # validation reads the .part file
        raise KeyboardInterrupt

    monkeypatch.setattr(common, "detect_layout", killed_while_validating)
    with pytest.raises(KeyboardInterrupt):
        common.load_dataset("hopper-medium")
    assert not path.exists()


def test_download_resumes_through_a_redirect(http_server, tmp_path):
    """The Robomimic host redirects before the file: the Range header must survive the redirect."""
    data = payload()
    http_server.put("a.hdf5", data)
    url, target, part = http_server.url("a.hdf5"), tmp_path / "a.hdf5", tmp_path / "a.hdf5.part"
    part.write_bytes(data[:70_000])
    http_server.set_mode("redirect")
    common.download(url, target)
    assert target.read_bytes() == data and not part.exists()
    assert [(r["path"], r["range"]) for r in http_server.requests] == [
        ("/a.hdf5", "bytes=70000-"),
        ("/moved/a.hdf5", "bytes=70000-"),
    ]


def test_download_without_content_length_keeps_all_bytes(http_server, tmp_path):
    data = payload()
    http_server.put("a.hdf5", data)
    http_server.set_mode("no_length")
    target = tmp_path / "a.hdf5"
    common.download(http_server.url("a.hdf5"), target, chunk_bytes=4096)
    assert target.read_bytes() == data


def test_download_refuses_a_range_other_than_asked_and_starts_over(http_server, tmp_path):
    data = payload()
    http_server.put("a.hdf5", data)
    url, target, part = http_server.url("a.hdf5"), tmp_path / "a.hdf5", tmp_path / "a.hdf5.part"
    part.write_bytes(data[:70_000])
    http_server.set_mode("wrong_range")
    with pytest.raises(DatasetError) as excinfo:
        common.download(url, target)
    assert "a range other than the one asked for" in one_line(excinfo)
    assert not target.exists() and not part.exists()  # appending it would have corrupted the file
    http_server.set_mode("normal")
    common.download(url, target)
    assert target.read_bytes() == data


def test_a_robosuite_14_controller_config_plays_as_its_15_form():
    """robomimic files made with robosuite <= 1.4 carry one arm's controller config ("control_delta",
    no "body_parts"); robosuite 1.5 rejects it as such. Converted, it must steer the robot exactly as
    the 1.5 config of the same controller does."""
    new = lift_env_args()
    right = {
        k: v
        for k, v in new["env_kwargs"]["controller_configs"]["body_parts"]["right"].items()
        if k not in ("gripper", "input_type", "input_ref_frame")
    }
    old = json.loads(json.dumps(new))
    old["env_kwargs"]["controller_configs"] = {**right, "control_delta": True}  # the 1.4 layout
    trails = []
    for env_args in (new, old):
        env = common.RobosuiteEnv(env_args)
        rng = np.random.default_rng(0)
        trails.append(np.stack([env.reset(seed=3)[0]] + [env.step(rng.uniform(-1, 1, 7))[0] for _ in range(10)]))
    np.testing.assert_array_equal(trails[0], trails[1])
    assert np.abs(trails[0][-1] - trails[0][0]).max() > 1e-3  # the actions moved the robot


def test_robosuite_episodes_end_at_success_and_at_the_horizon_and_success_is_latched():
    env = common.RobosuiteEnv(lift_env_args())
    # the horizon: 400 steps of holding still, truncated on the last one only, never a success
    env.reset(seed=0)
    ends = [env.step(np.zeros(7))[2:4] for _ in range(common.ROBOMIMIC_HORIZON)]
    assert ends[-1] == (False, True) and all(end == (False, False) for end in ends[:-1])
    # success: the cube lifted 20 cm above the table pays 1 and ends the episode at once
    env.reset(seed=0)
    cube = env.env.cube.joints[0]
    qpos = env.env.sim.data.get_joint_qpos(cube).copy()
    qpos[2] += 0.2
    env.env.sim.data.set_joint_qpos(cube, qpos)
    env.env.sim.forward()
    _, reward, terminated, truncated, info = env.step(np.zeros(7))
    assert (reward, terminated, truncated, info["success"]) == (1.0, True, False, True)

    # in a batch, a success stays counted after the task undoes it, and an ended env is not stepped again
    class SucceedsAtStep2EndsAt3(gym.Env):
        observation_space = gym.spaces.Box(-1, 1, (1,))
        action_space = gym.spaces.Box(-1, 1, (1,))

        def reset(self, *, seed=None, options=None):
            self.t = 0
            return np.zeros(1, np.float32), {}

        def step(self, action):
            self.t += 1
            assert self.t <= 3, "stepped after its episode ended"
            return np.zeros(1, np.float32), float(self.t == 2), self.t == 3, False, {"success": self.t == 2}

    envs = common.BatchedEnvs([SucceedsAtStep2EndsAt3(), SucceedsAtStep2EndsAt3()])
    envs.reset([0, 1])
    for _ in range(3):
        envs.step(np.zeros((2, 1)))
    assert envs.successes.tolist() == [True, True] and envs.done.all()
