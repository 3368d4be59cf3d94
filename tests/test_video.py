"""--capture-video: the first env of an evaluation batch records its episode, in gymnasium MuJoCo
(EGL offscreen) and in robosuite (agentview camera), in this process or in a worker."""

import os
import subprocess
import sys
from pathlib import Path

import bc
import imageio
import numpy as np
import pytest
from test_bc import tiny

import common

ROOT = Path(__file__).resolve().parents[1]


def play_and_save(data, path, workers):
    """Two envs, random actions until both end; the steps env 0 took, and the video it saved."""
    envs = data.make_envs(2, workers, capture_video=True)
    rng = np.random.default_rng(0)
    try:
        envs.reset([0, 1])
        steps, done = 0, np.zeros(2, dtype=bool)
        while not done.all():
            was_live = not done[0]
            _, _, done = envs.step(rng.uniform(-1, 1, (2, data.act_dim)).astype(np.float32))
            steps += was_live
        return steps, envs.save_video(path)
    finally:
        envs.close()


def frames_of(path):
    reader = imageio.get_reader(str(path), format="FFMPEG")
    frames = np.stack([frame for frame in reader])  # not list(reader): its len() is inf
    return frames, reader.get_meta_data()["fps"]


@pytest.mark.slow  # episodes rendered offscreen, on the CPU here
@pytest.mark.parametrize("benchmark, workers", [("d4rl", 0), ("robomimic", 1)])
def test_the_first_env_records_its_episode(benchmark, workers, d4rl_file, robomimic_file, tmp_path):
    data = common.load_dataset(str(d4rl_file if benchmark == "d4rl" else robomimic_file))
    steps, video = play_and_save(data, tmp_path / "videos" / "0.mp4", workers)
    assert video == tmp_path / "videos" / "0.mp4" and not list(video.parent.glob("*.tmp*"))
    frames, fps = frames_of(video)
    assert len(frames) == steps + 1  # the reset frame, then one per step
    assert frames.shape[1:] == (common.VIDEO_SIZE, common.VIDEO_SIZE, 3)
    assert frames.std() > 10 and np.abs(frames[-1].astype(int) - frames[0]).mean() > 1  # a picture, and it moves
    assert fps == (125 if benchmark == "d4rl" else common.ROBOSUITE_CONTROL_FREQ)


@pytest.mark.slow  # episodes rendered offscreen, on the CPU here
def test_a_run_with_capture_video_writes_one_video_per_evaluation(d4rl_file, tmp_path):
    bc.main(
        tiny(bc, d4rl_file, tmp_path / "run", capture_video=True, eval_episodes=1, final_eval_episodes=1, eval_envs=1)
    )
    assert sorted(p.name for p in (tmp_path / "run" / "videos").iterdir()) == ["10.mp4", "5.mp4"]


def test_without_capture_video_nothing_renders(d4rl_file, tmp_path):
    envs = common.load_dataset(str(d4rl_file)).make_envs(1, 0)
    assert not isinstance(envs.envs[0], common.EpisodeRecorder) and envs.envs[0].render_mode is None
    assert envs.save_video(tmp_path / "x.mp4") is None and not (tmp_path / "x.mp4").exists()


def test_a_renderer_that_cannot_start_is_one_line_before_training(d4rl_file, tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    result = subprocess.run(
        [
            sys.executable,
            str(root / "algos" / "bc.py"),
            "--dataset",
            str(d4rl_file),
            "--capture-video",
            "--run-dir",
            str(tmp_path / "run"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "MUJOCO_GL": "osmesa"},
    )  # no OSMesa library here
    assert result.returncode == 1
    assert (
        result.stderr.strip().splitlines()[-1].startswith("error: --capture-video: Hopper-v4 cannot render offscreen")
    )
    assert "MUJOCO_GL=egl" in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "run").exists()  # before anything is written


UUID = "GPU-5a3c1e2b-0000-1111-2222-333344445555"


@pytest.mark.parametrize(
    "visible, chosen, expected",
    [
        (None, None, None),  # nothing said: the renderer's own choice
        ("", None, 0),  # no GPU visible: the first EGL device (Mesa's software one where no GPU is)
        ("0", None, 0),
        ("3", None, 3),  # benchmark.sh's runs: one GPU each, rendered on it
        ("2,3", None, 2),  # cuda:0 of this process is GPU 2
        (UUID, None, None),  # a UUID names no EGL device
        ("MIG-5a3c1e2b-0000-1111-2222-333344445555", None, None),
        (UUID, "1", 1),  # MUJOCO_EGL_DEVICE_ID wins
        ("3", "0", 0),
    ],
)
def test_render_device_follows_the_gpu_the_run_computes_on(visible, chosen, expected, monkeypatch):
    """Where EGL does not say which CUDA device each of its devices is (no NVIDIA EGL): CUDA_VISIBLE_DEVICES' rule."""
    monkeypatch.setattr(common, "egl_cuda_devices", lambda: [None])  # Mesa's software device only, as here
    set_environment(monkeypatch, CUDA_VISIBLE_DEVICES=visible, MUJOCO_EGL_DEVICE_ID=chosen)
    assert common.render_device() == expected


def set_environment(monkeypatch, **values):
    for name, value in values.items():
        if value is None:
            monkeypatch.delenv(name, raising=False)
        else:
            monkeypatch.setenv(name, value)


# EGL's device list as egl_cuda_devices gives it: each device's EGL_CUDA_DEVICE_NV, None for one that is no CUDA GPU
PERMUTED = [None, 2, 1, 0, 5, 3, 4, 6]  # Mesa's software device first, then seven GPUs in an order of EGL's own


@pytest.mark.parametrize(
    "devices, cuda_device, expected",
    [
        (PERMUTED, 0, 3),
        (PERMUTED, 5, 4),
        (PERMUTED, 7, None),  # no such CUDA device
        ([None, None, 0, None], 0, 2),  # CUDA_VISIBLE_DEVICES=2: EGL's others are outside what CUDA sees
        ([None], 0, None),  # Mesa's alone
        ([], 0, None),  # EGL lists nothing
        ([0, 1, 0], 0, None),  # two say they are cuda:0: no guess
    ],
)
def test_the_egl_device_of_a_cuda_device(devices, cuda_device, expected):
    assert common.egl_device_of_cuda(devices, cuda_device) == expected


@pytest.mark.parametrize(
    "visible, chosen, devices, expected",
    [
        ("3", None, [None, None, None, None, 0, None, None, None], 4),  # a sweep's run on GPU 3: EGL's device 4
        (None, None, PERMUTED, 3),  # every GPU visible: cuda:0's
        ("2,3", None, [None, 1, None, 0], 3),
        (UUID, None, [None, 0], 1),  # a UUID names no EGL device, but CUDA's device 0 does
        ("3", None, [None], 3),  # no NVIDIA EGL: CUDA_VISIBLE_DEVICES' rule
        ("3", None, [], 3),
        ("3", "6", [None, 0], 6),  # MUJOCO_EGL_DEVICE_ID still wins, EGL not asked
        ("", None, [None, 0], 0),  # no GPU visible: the first EGL device, EGL not asked
    ],
)
def test_render_device_is_the_egl_device_of_cuda_0_where_egl_says(visible, chosen, devices, expected, monkeypatch):
    asked = []
    monkeypatch.setattr(common, "egl_cuda_devices", lambda: asked.append(1) or devices)
    set_environment(monkeypatch, CUDA_VISIBLE_DEVICES=visible, MUJOCO_EGL_DEVICE_ID=chosen)
    assert common.render_device() == expected
    assert asked == ([] if chosen is not None or visible == "" else [1])


def test_robomimic_videos_on_a_gpu_named_by_uuid_render_on_its_egl_device(monkeypatch):
    monkeypatch.setattr(common, "egl_cuda_devices", lambda: [None, 0])
    set_environment(monkeypatch, CUDA_VISIBLE_DEVICES=UUID, MUJOCO_EGL_DEVICE_ID=None, MUJOCO_GL="egl")
    common.use_render_device("robomimic")  # without the EGL list: one line, robosuite needs an index
    assert os.environ["MUJOCO_EGL_DEVICE_ID"] == "1"


def test_the_egl_query_runs_on_this_machines_egl():
    """egl_cuda_devices against the real libEGL: a list, each entry a CUDA ordinal or None; on a machine without
    NVIDIA's driver (Mesa's EGL) no device is a CUDA device."""
    devices = common.egl_cuda_devices()
    assert isinstance(devices, list) and all(d is None or (isinstance(d, int) and d >= 0) for d in devices)
    if not Path("/dev/nvidiactl").exists():
        assert set(devices) <= {None}


def test_robosuite_does_not_refuse_an_egl_id_outside_cuda_visible_devices(robomimic_file):
    """robosuite asserts at import that MUJOCO_EGL_DEVICE_ID appears in CUDA_VISIBLE_DEVICES, but EGL's id of
    GPU 3 may be 4: the env is made, and the id is kept for the renderer."""
    code = (
        "import os, common\n"
        f"env = common.load_dataset({str(robomimic_file)!r}).make_env()\n"
        "env.reset(seed=0)\n"
        "print(os.environ['MUJOCO_EGL_DEVICE_ID'])\n"
    )
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": "3", "MUJOCO_EGL_DEVICE_ID": "4", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split()[-1] == "4"


def test_a_render_device_that_is_not_an_index_is_one_line(monkeypatch):
    monkeypatch.setenv("MUJOCO_EGL_DEVICE_ID", "first")
    with pytest.raises(common.DatasetError, match="MUJOCO_EGL_DEVICE_ID must be an EGL device index"):
        common.render_device()


def capture_run(dataset, visible, tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_EGL_DEVICE_ID"}
    env.update(CUDA_VISIBLE_DEVICES=visible, OMP_NUM_THREADS="1")
    root = Path(__file__).resolve().parents[1]
    return subprocess.run(
        [sys.executable, str(root / "algos" / "bc.py"), "--dataset", str(dataset), "--capture-video", "--epochs", "1",
         "--steps-per-epoch", "2", "--hidden-dim", "16", "--eval-episodes", "1", "--final-eval-episodes", "1",
         "--eval-envs", "1", "--eval-workers", "0", "--run-dir", str(tmp_path / "run")],
        capture_output=True, text=True, timeout=600, env=env,
    )  # fmt: skip


@pytest.mark.slow  # episodes rendered offscreen, on the CPU here
@pytest.mark.parametrize("benchmark", ["d4rl", "robomimic"])
@pytest.mark.parametrize("visible", ["", "0", UUID])
def test_each_visible_devices_value_records_a_video_or_gives_one_line(
    benchmark, visible, d4rl_file, robomimic_file, tmp_path
):
    result = capture_run(d4rl_file if benchmark == "d4rl" else robomimic_file, visible, tmp_path)
    if result.returncode == 0:
        videos = sorted((tmp_path / "run" / "videos").glob("*.mp4"))
        assert [v.name for v in videos] == ["2.mp4"] and frames_of(videos[0])[0].std() > 10
    else:
        assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr[-2000:]
        errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
        assert len(errors) == 1 and "--capture-video" in errors[0]
        assert not (tmp_path / "run").exists()
    # here, where EGL's first device is Mesa's: an index or no GPU records; a UUID records on D4RL
    # (MuJoCo's own choice of device) and is one line on robomimic (robosuite needs an index)
    assert (result.returncode == 0) == (visible != UUID or benchmark == "d4rl"), result.stderr[-2000:]
