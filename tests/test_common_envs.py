"""common.py's evaluation envs and workers: the gymnasium MuJoCo and robosuite envs a dataset makes
(and the checks of its observations against the data), BatchedEnvs in this process and in worker
processes, and the score.
"""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
from fixtures import d4rl_arrays, lift_env_args, one_line, rewrite_object, write_d4rl

import common
from common import DatasetError

pytestmark = [
    # gymnasium warns that Hopper-v4 has a v5; D4RL's data matches v4's model, so v4 is deliberate
    pytest.mark.filterwarnings("ignore:.*is out of date:DeprecationWarning"),
    pytest.mark.usefixtures("isolated_cache"),  # conftest.py: no test touches the real D4RL cache
]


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


def test_robomimic_object_layout_of_robosuite_14_is_rejected(robomimic_file, tmp_path):
    def flip(obj):  # robosuite 1.4 stored the eef-to-object vector, 1.5 stores object minus eef
        obj = obj.copy()
        obj[:, 7:10] *= -1
        return obj

    ds = common.load_dataset(str(rewrite_object(robomimic_file, tmp_path / "lift_flipped.hdf5", flip)))
    with pytest.raises(DatasetError) as excinfo:
        ds.make_env()
    assert "robosuite 1.5" in one_line(excinfo)


def test_robomimic_observation_dim_mismatch(robomimic_file, tmp_path):
    ds = common.load_dataset(str(rewrite_object(robomimic_file, tmp_path / "lift_short.hdf5", lambda o: o[:, :9])))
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


@pytest.mark.slow  # robosuite episodes (the D4RL test above holds the promise)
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


@pytest.mark.parametrize("layout", ["d4rl", pytest.param("robomimic", marks=pytest.mark.slow)])  # robosuite episodes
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


def test_eval_workers_default_per_benchmark(d4rl_file, monkeypatch):
    monkeypatch.setattr(common.os, "sched_getaffinity", lambda pid: {0, 1, 2})
    assert common.default_eval_workers("robomimic") == 3 and common.default_eval_workers("d4rl") == 0
    hopper = common.load_dataset(str(d4rl_file)).make_envs(2)
    assert not hopper.workers and len(hopper.envs) == 2
    hopper.close()


@pytest.mark.slow  # robosuite envs made in worker processes
def test_robomimic_gets_no_more_eval_workers_than_envs(robomimic_file, monkeypatch):
    monkeypatch.setattr(common.os, "sched_getaffinity", lambda pid: {0, 1, 2})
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

    # an env id that is not a string: a bug, not bad input (an id gymnasium lacks is a DatasetError of its own)
    make_env = functools.partial(common._make_batch_env, "d4rl", 7, None, np.zeros((1, 11)), False)
    with pytest.raises(DatasetError) as excinfo:
        common.BatchedEnvs.in_workers(make_env, 3, 2, "env-7")
    assert one_line(excinfo).startswith("evaluation worker 0 of env-7 (envs [0, 2]) TypeError: ")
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


@pytest.mark.slow  # robosuite episodes (400 steps)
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
