"""Builders of small HDF5 files in the D4RL and robomimic layouts, for the tests.

`write_d4rl` / `write_robomimic` write exactly the arrays they are given (edge-case tests);
`make_hopper_file` / `make_lift_file` step the real simulators so that the observations are
real and the evaluation-env checks in `common` pass (the `d4rl_file` / `robomimic_file`
fixtures in conftest.py are made with them).
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import runpy
import shutil
import signal
import subprocess
import sys
import traceback
from pathlib import Path

import h5py
import numpy as np

# datasets made in the real simulators, kept beside the checkout (never committed); tests using
# them are skipped where the folder is absent (see `shared_dataset`)
SHARED_DATASETS = Path(os.environ.get("SHARED_DATASETS", Path(__file__).resolve().parents[2] / "shared" / "datasets"))


def shared_dataset(stem: str) -> Path:
    """SHARED_DATASETS/<stem>.hdf5, or skip the test where it is absent. Under CI=true a missing file
    fails instead where the data was moved rather than never there: the folder exists without it, or
    .hdf5 files lie elsewhere in the folder above. So renaming the datasets (or one file) cannot
    turn CI green, and a machine with no datasets at all still skips."""
    import pytest

    path = SHARED_DATASETS / f"{stem}.hdf5"
    if path.exists():
        return path
    above = SHARED_DATASETS.parent
    moved = SHARED_DATASETS.exists() or (above.exists() and any(above.rglob("*.hdf5")))
    if os.environ.get("CI", "").lower() == "true" and moved:
        pytest.fail(f"{path} is missing, but the shared datasets are there: was it renamed?")
    pytest.skip(f"{path} is absent")


ROOT = Path(__file__).resolve().parents[1]


def run_script(script: str, *args, in_process: bool = False) -> subprocess.CompletedProcess:
    """`python algos/<script>.py args` as a user runs it: its exit status and what it printed. With `in_process`,
    the script's `__main__` block runs in this process instead (runpy), as the interpreter runs it (a SystemExit
    with a message prints it and exits 1, an uncaught exception prints its traceback), without the seconds a new
    python spends importing torch; output written below Python (a C library's) is not captured then, so the full
    suite runs each such case in a new python too (`runner_params`)."""
    command = [str(ROOT / "algos" / f"{script}.py"), *map(str, args)]
    if not in_process:
        return subprocess.run([sys.executable, *command], capture_output=True, text=True, timeout=300)
    argv, handlers = sys.argv, {s: signal.getsignal(s) for s in (signal.SIGUSR1, signal.SIGTERM)}  # the script's own
    out, err = io.StringIO(), io.StringIO()
    sys.argv = command
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                runpy.run_path(command[0], run_name="__main__")
                code = 0
            except SystemExit as stopped:
                if stopped.code is None or isinstance(stopped.code, int):
                    code = stopped.code or 0
                else:
                    print(stopped.code, file=sys.stderr)
                    code = 1
            except Exception:
                traceback.print_exc()
                code = 1
    finally:
        sys.argv = argv
        for s, handler in handlers.items():
            signal.signal(s, handler)
    return subprocess.CompletedProcess(command, code, out.getvalue(), err.getvalue())


def runner_params(cases, fast) -> list:
    """pytest params (*case, runner) for a test that runs a script: each case in `fast` in this process in the fast
    tier, and every case in a new python, as a user runs it, in the full suite."""
    import pytest

    return [pytest.param(*case, "in_process") for case in cases if case in fast] + [
        pytest.param(*case, "new_python", marks=pytest.mark.slow) for case in cases
    ]


# env_args of SHARED_DATASETS/lift_mg_like.hdf5 (robosuite 1.5.2, Panda, OSC_POSE composite
# controller, 20 Hz), copied verbatim so the fixtures do not need the shared folder;
# test_common_parsing checks that it still equals the shared file's.
LIFT_ENV_ARGS_JSON = (
    '{"env_name": "Lift", "type": 1, "env_version": "1.5.2", "env_kwargs": {"robots": ["Panda"], '
    '"controller_configs": {"type": "BASIC", "body_parts": {"right": {"type": "OSC_POSE", "input_max": 1, '
    '"input_min": -1, "output_max": [0.05, 0.05, 0.05, 0.5, 0.5, 0.5], "output_min": [-0.05, -0.05, -0.05, '
    '-0.5, -0.5, -0.5], "kp": 150, "damping_ratio": 1, "impedance_mode": "fixed", "kp_limits": [0, 300], '
    '"damping_ratio_limits": [0, 10], "position_limits": null, "orientation_limits": null, '
    '"uncouple_pos_ori": true, "input_type": "delta", "input_ref_frame": "base", "interpolation": null, '
    '"ramp_ratio": 0.2, "gripper": {"type": "GRIP"}}}}, "has_renderer": false, "has_offscreen_renderer": '
    'false, "ignore_done": true, "use_object_obs": true, "use_camera_obs": false, "reward_shaping": false, '
    '"control_freq": 20}}'
)


def lift_env_args() -> dict:
    return json.loads(LIFT_ENV_ARGS_JSON)


# ---------------------------------------------------------------------------------------------
# Exact writers
# ---------------------------------------------------------------------------------------------


def write_d4rl(path: Path, attrs: dict | None = None, **arrays) -> Path:
    """An HDF5 file with one top-level dataset per keyword (written as given), plus file attrs."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        for key, value in arrays.items():
            f.create_dataset(key, data=np.asarray(value))
        for key, value in (attrs or {}).items():
            f.attrs[key] = value
    return path


def d4rl_arrays(lengths, ends, obs_dim: int = 11, act_dim: int = 3, seed: int = 0, rewards=None) -> dict:
    """D4RL-layout arrays for trajectories of `lengths`, each ending as `ends[i]`.

    `ends[i]` is "terminal", "timeout", "both" or None (a trailing piece with no end flag).
    Observations are random, next_observations[t] = observations[t + 1] inside a trajectory.
    Rewards are random float32 unless given.
    """
    rng = np.random.default_rng(seed)
    n = int(sum(lengths))
    terminals = np.zeros(n, dtype=bool)
    timeouts = np.zeros(n, dtype=bool)
    last = np.cumsum(lengths) - 1
    for i, end in zip(last, ends):
        terminals[i] = end in ("terminal", "both")
        timeouts[i] = end in ("timeout", "both")
    obs = rng.standard_normal((n + 1, obs_dim)).astype(np.float32)
    if rewards is None:
        rewards = rng.uniform(-1, 3, n).astype(np.float32)
    return dict(
        observations=obs[:-1].copy(),
        actions=rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
        rewards=np.asarray(rewards),
        terminals=terminals,
        timeouts=timeouts,
        next_observations=obs[1:].copy(),
    )


def robomimic_demo(length: int, obj_dim: int = 10, seed: int = 0, rewards=None, dtype=np.float32) -> dict:
    """A random demo dict for `write_robomimic` (robomimic's low-dim keys, `object` of `obj_dim`)."""
    rng = np.random.default_rng(seed)
    sizes = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2, "object": obj_dim}
    full = {k: rng.standard_normal((length + 1, d)).astype(dtype) for k, d in sizes.items()}
    rewards = np.zeros(length) if rewards is None else np.asarray(rewards, dtype=np.float64)
    return dict(
        obs={k: v[:-1].copy() for k, v in full.items()},
        next_obs={k: v[1:].copy() for k, v in full.items()},
        actions=rng.uniform(-1, 1, (length, 7)).astype(dtype),
        rewards=rewards.astype(dtype),
        dones=(rewards > 0).astype(np.int64),
    )


def write_robomimic(path: Path, demos, env_args: dict | str, total: int | None = None, mask: bool = False) -> Path:
    """A robomimic-layout file: data/<demo>/{obs/<k>, next_obs/<k>, actions, rewards, dones[, states]}.

    `demos` is a list (written as demo_0, demo_1, ...) or a dict name -> demo; each demo is a dict
    with keys obs, next_obs (dicts key -> array), actions, rewards, dones and optionally states;
    any key left out of a demo is not written (to make broken files).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not isinstance(demos, dict):
        demos = {f"demo_{i}": d for i, d in enumerate(demos)}
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        if env_args is not None:
            data.attrs["env_args"] = env_args if isinstance(env_args, str) else json.dumps(env_args)
        count = 0
        for name, demo in demos.items():
            group = data.create_group(name)
            for key, value in demo.items():
                if isinstance(value, dict):
                    sub = group.create_group(key)
                    for k, v in value.items():
                        sub.create_dataset(k, data=np.asarray(v))
                else:
                    group.create_dataset(key, data=np.asarray(value))
            if "actions" in demo:
                group.attrs["num_samples"] = len(demo["actions"])
                count += len(demo["actions"])
        data.attrs["total"] = count if total is None else total
        if mask:  # real robomimic files carry train/valid filter keys beside data/
            names = np.array([n.encode() for n in demos])
            f.create_dataset("mask/train", data=names[: max(1, len(names) - 1)])
            f.create_dataset("mask/valid", data=names[max(1, len(names) - 1) :])
    return path


def one_line(excinfo) -> str:
    """The message of a raised error, checked to be one line."""
    message = str(excinfo.value)
    assert message and "\n" not in message, repr(message)
    return message


def rewrite_object(src: Path, dst: Path, change) -> Path:
    """A copy of the robomimic file `src` at `dst` whose `object` observations are `change(object)`."""
    shutil.copy(src, dst)
    with h5py.File(dst, "r+") as f:
        for demo in f["data"]:
            for part in ("obs", "next_obs"):
                group = f["data"][demo][part]
                obj = change(group["object"][()])
                del group["object"]
                group.create_dataset("object", data=obj)
    return dst


# ---------------------------------------------------------------------------------------------
# Files made in the real simulators
# ---------------------------------------------------------------------------------------------

# (joint stiffness of the PD "stand still" policy, action noise, step limit) per trajectory: a stiff
# policy stands until its step limit (a timeout), a limp or noisy one falls (a terminal)
_HOPPER_PLAN = [
    (1.0, 0.05, 200),
    (0.0, 0.5, 300),
    (1.0, 0.2, 120),
    (0.0, 1.0, 300),
    (3.0, 0.1, 150),
    (0.0, 0.0, 300),
    (1.0, 0.3, 80),
    (0.0, 0.2, 300),
    (0.5, 0.1, 250),
    (0.0, 0.8, 300),
    (2.0, 0.05, 60),
    (0.0, 0.05, 300),
    (1.0, 0.1, 100),
    (0.0, 0.3, 300),
    (5.0, 0.2, 90),
    (0.0, 1.0, 300),
]


def make_hopper_file(path: Path, seed: int = 0, partial_steps: int = 40) -> Path:
    """A D4RL-layout file of gymnasium Hopper-v4 rollouts of noisy PD "stand still" policies.

    Trajectories end with a terminal (the hopper fell), a timeout (it reached its step limit),
    and the file ends with a trailing piece of `partial_steps` steps that has neither flag.
    Returns vary from a few points (falls) to about 1 per step (standing).
    """
    import gymnasium as gym

    env = gym.make("Hopper-v4")
    rng = np.random.default_rng(seed)
    rows = {k: [] for k in ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations")}
    plan = _HOPPER_PLAN + [(1.0, 0.05, partial_steps)]
    for k, (stiffness, noise, limit) in enumerate(plan):
        obs, _ = env.reset(seed=seed * 1000 + k)
        is_last_piece = k == len(plan) - 1
        for t in range(limit):
            pd = -stiffness * obs[2:5] - 0.1 * stiffness * obs[8:11]
            action = np.clip(pd + noise * rng.standard_normal(3), -1, 1).astype(np.float32)
            next_obs, reward, terminated, _, _ = env.step(action)
            rows["observations"].append(obs)
            rows["actions"].append(action)
            rows["rewards"].append(reward)
            rows["terminals"].append(terminated)
            rows["timeouts"].append(not terminated and t == limit - 1 and not is_last_piece)
            rows["next_observations"].append(next_obs)
            obs = next_obs
            if terminated:
                break
    env.close()
    arrays = {
        k: np.asarray(v, dtype=np.float32 if k not in ("terminals", "timeouts") else bool) for k, v in rows.items()
    }
    return write_d4rl(path, attrs={"env": "Hopper-v4"}, **arrays)


LIFT_SUCCESS = {1: [7], 3: [5, 6, 7], 4: [14], 5: [9]}  # demo -> steps whose reward is 1 (0 after)


def make_lift_file(
    path: Path, num_demos: int = 6, steps: int = 15, seed: int = 0, successes=None, shaped: bool = False
) -> Path:
    """A robomimic-layout file of robosuite Lift rollouts under random arm actions.

    The observations are robosuite's own (so make_robomimic_env's checks pass); success is
    marked by hand: reward (and done) 1 on the steps in `successes[demo]`, 0 elsewhere (`shaped`:
    a draw in [0, 0.5) there, as a low_dim_dense file's shaped rewards), so a successful demo's
    reward can go back below 1 after its success.
    """
    import common

    successes = LIFT_SUCCESS if successes is None else successes
    env = common.RobosuiteEnv(lift_env_args())
    raw = env.env
    rng = np.random.default_rng(seed)
    keys = {
        "robot0_eef_pos": "robot0_eef_pos",
        "robot0_eef_quat": "robot0_eef_quat",
        "robot0_gripper_qpos": "robot0_gripper_qpos",
        "object": "object-state",
        "robot0_joint_pos": "robot0_joint_pos",
    }  # the last one is extra: parsers must ignore it
    demos = []
    for d in range(num_demos):
        flat, _ = env.reset(seed=seed * 1000 + d)  # seeds robosuite's placement sampler, then resets
        obs = raw._get_observations()  # a pure read (force_update=True would perturb the next step)
        assert np.array_equal(
            flat, np.concatenate([obs[keys[k]] for k in common.ROBOMIMIC_OBS_KEYS]).astype(np.float32)
        )
        trail = [obs]
        actions = []
        for _ in range(steps):
            action = rng.uniform(-0.6, 0.6, 7)
            action[-1] = rng.choice([-1.0, 1.0])
            obs, _, _, _ = raw.step(action)
            trail.append(obs)
            actions.append(action)
        rewards = rng.uniform(0.0, 0.5, steps).astype(np.float32) if shaped else np.zeros(steps, dtype=np.float32)
        rewards[successes.get(d, [])] = 1.0
        demos.append(
            dict(
                obs={k: np.stack([o[v] for o in trail[:-1]]).astype(np.float32) for k, v in keys.items()},
                next_obs={k: np.stack([o[v] for o in trail[1:]]).astype(np.float32) for k, v in keys.items()},
                actions=np.asarray(actions, dtype=np.float32),
                rewards=rewards,
                dones=(rewards == 1.0).astype(np.int64),
            )
        )
    env.close()
    return write_robomimic(path, demos, LIFT_ENV_ARGS_JSON)


# ---------------------------------------------------------------------------------------------
# Reading a run folder
# ---------------------------------------------------------------------------------------------

EVAL_COLUMNS = ["epoch", "step", "wall_s", "return_mean", "return_std", "score"]


def read_evals(run_dir) -> list[dict]:
    """The rows of a run's evals.csv, checking its documented columns."""
    with open(Path(run_dir) / "evals.csv") as f:
        rows = list(csv.DictReader(f))
    assert rows and list(rows[0]) == EVAL_COLUMNS
    return rows


def numbers(rows) -> list[dict]:
    """evals.csv rows without the wall-clock column (what must repeat exactly)."""
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


def wandb_records(path) -> list:
    """The records of a wandb offline `run-<id>.wandb` file (wandb's protobuf `Record`s, in its
    LevelDB-style log: a 7-byte file header, then 32 KiB blocks of checksummed chunks). wandb's
    own reader left the Python package with its Go core; the test needs to read what was logged."""
    import struct

    from wandb.proto import wandb_internal_pb2

    data = Path(path).read_bytes()
    assert data[:4] == b":W&B", f"{path} is not a wandb log"
    records, pos, chunks, block = [], 7, b"", 32768
    while pos + 7 <= len(data):
        if block - pos % block < 7:  # a block's tail too short for a chunk header is padding
            pos += block - pos % block
            continue
        length, kind = struct.unpack("<HB", data[pos + 4 : pos + 7])
        chunks += data[pos + 7 : pos + 7 + length]
        pos += 7 + length
        if kind in (1, 4):  # a whole record, or the last chunk of one
            records.append(wandb_internal_pb2.Record.FromString(chunks))
            chunks = b""
    return records


def wandb_history(path) -> dict:
    """{step: {key: value}} of what a wandb offline run file logged."""
    history = {}
    for record in wandb_records(path):
        if record.WhichOneof("record_type") == "history":
            items = {item.key or "/".join(item.nested_key): json.loads(item.value_json) for item in record.history.item}
            history.setdefault(items.pop("_step"), {}).update(items)
    return history


def make_minari_hopper(dataset_id: str, num_episodes: int, max_steps: int, **metadata) -> list:
    """A Minari dataset `dataset_id` under MINARI_DATASETS_PATH (the caller sets it): `num_episodes` Hopper-v5
    episodes of random actions (seeds 0, 1, ...), each at most `max_steps`; returns the episodes as played, each a
    dict of arrays (observations has one row more than the others). `metadata`: more of create_dataset_from_buffers'
    arguments (reference scores)."""
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    env = gym.make("Hopper-v5", max_episode_steps=max_steps)
    rng = np.random.default_rng(0)
    episodes = []
    for i in range(num_episodes):
        obs, _ = env.reset(seed=i)
        ep = {"observations": [obs], "actions": [], "rewards": [], "terminations": [], "truncations": []}
        done = False
        while not done:
            action = (0.3 * rng.uniform(-1, 1, 3)).astype(np.float32)
            obs, reward, terminated, truncated, _ = env.step(action)
            for key, value in zip(list(ep), (obs, action, reward, terminated, truncated)):
                ep[key].append(value)
            done = terminated or truncated
        episodes.append({k: np.array(v) for k, v in ep.items()})
    minari.create_dataset_from_buffers(
        dataset_id,
        [EpisodeBuffer(id=i, **ep) for i, ep in enumerate(episodes)],
        env="Hopper-v5",
        eval_env=gym.make("Hopper-v5", max_episode_steps=max_steps).spec,
        algorithm_name="random",
        data_format="hdf5",
        **metadata,
    )
    return episodes
