"""--capture-video: the first env of an evaluation batch records its episode, in gymnasium MuJoCo
(EGL offscreen) and in robosuite (agentview camera), in this process or in a worker."""

import bc
import imageio
import numpy as np
import pytest
from test_bc import tiny

import common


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
