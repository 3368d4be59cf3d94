"""benchmark.sh on a GPU box, held on this CPU machine with a fake `nvidia-smi` on PATH (benchmark.sh only
reads its list and the environment): which GPUs the runs are spread over, how many run at once, what each
run is told (CUDA_VISIBLE_DEVICES, CUDA_DEVICE_ORDER, OMP_NUM_THREADS, --device cuda; no MUJOCO_EGL_DEVICE_ID),
its GPU settings' refusals, and what SLURM tasks and the report job ask for. The whole file, with the
benchmark tests, also passes on a fake one-GPU box (the last test)."""

import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = (
    "ALGOS",
    "DATASETS",
    "SEEDS",
    "JOBS",
    "CUDA_VISIBLE_DEVICES",
    "MUJOCO_EGL_DEVICE_ID",
    "GPUS",
    "RUNS_PER_GPU",
    "CUDA_DEVICE_ORDER",
    "SBATCH_ARGS",
    "REPORT_SBATCH_ARGS",
    "LAUNCHER",
)
UUIDS = [f"GPU-{c * 8}-1111-2222-3333-{c * 12}" for c in "abcd"]


@pytest.fixture
def four_gpus(tmp_path):
    """A folder holding an `nvidia-smi` whose -L lists four GPUs, as the real one prints them."""
    folder = tmp_path / "fakebin"
    folder.mkdir()
    lines = "".join(f'echo "GPU {i}: NVIDIA H100 80GB HBM3 (UUID: {u})"\n' for i, u in enumerate(UUIDS))
    (folder / "nvidia-smi").write_text("#!/bin/sh\n" + lines)
    (folder / "nvidia-smi").chmod(0o755)
    return folder


def bench(*args, cwd, path_first=None, path=None, **env):
    """benchmark.sh with `path_first` first on PATH (the no_gpus fixture's PATH, whose nvidia-smi lists no
    GPU), or with PATH `path`."""
    full = {k: v for k, v in os.environ.items() if k not in SETTINGS}
    full.update({"PYTHON": sys.executable, "ALGOS": "bc", "SEEDS": "0", **env})
    if path_first:
        full["PATH"] = f"{path_first}:{full['PATH']}"
    if path:
        full["PATH"] = path
    return subprocess.run(["bash", str(ROOT / "benchmark.sh"), *args], cwd=cwd, env=full, capture_output=True,
                          text=True, timeout=120)  # fmt: skip


def placements(stdout):
    """[(CUDA_VISIBLE_DEVICES, MUJOCO_EGL_DEVICE_ID)] of each dry-run command line, in order."""
    out = []
    for line in stdout.splitlines():
        if not line or line.startswith("#"):
            continue
        words = shlex.split(line)
        env = dict(w.split("=", 1) for w in words if "=" in w and not w.startswith("-") and w.isascii())
        assert words[len(env)] == sys.executable, line  # the assignments, then the command
        out.append((env.get("CUDA_VISIBLE_DEVICES"), env.get("MUJOCO_EGL_DEVICE_ID")))
    return out


def commands_of(stdout):
    """Each dry-run command line's words, less the environment assignments before it."""
    lines = [shlex.split(line) for line in stdout.splitlines() if line and not line.startswith("#")]
    return [words[words.index(sys.executable) :] for words in lines]


def jobs(stdout):
    return int(stdout.strip().splitlines()[-1].rsplit("JOBS=", 1)[1].rstrip(")"))


def test_runs_spread_over_every_gpu_nvidia_smi_lists_one_per_gpu(tmp_path, four_gpus):
    proc = bench("--dry-run", cwd=tmp_path, path_first=four_gpus)
    assert proc.returncode == 0, proc.stderr
    assert jobs(proc.stdout) == 4
    assert placements(proc.stdout) == [(str(k % 4), None) for k in range(11)]  # the script finds its EGL device
    assert all(commands_of(proc.stdout)[k][-2:] == ["--device", "cuda"] for k in range(11))


def test_runs_per_gpu_multiplies_the_runs_at_once(tmp_path, four_gpus):
    proc = bench("--dry-run", cwd=tmp_path, path_first=four_gpus, RUNS_PER_GPU="2")
    assert proc.returncode == 0, proc.stderr
    assert jobs(proc.stdout) == 8
    assert placements(proc.stdout)[:8] == [(str(k % 4), None) for k in range(8)]  # slot k on GPU k % 4


def test_the_users_cuda_visible_devices_are_the_gpus_used(tmp_path, four_gpus):
    proc = bench("--dry-run", cwd=tmp_path, path_first=four_gpus, CUDA_VISIBLE_DEVICES="2,3")
    assert proc.returncode == 0, proc.stderr
    assert jobs(proc.stdout) == 2
    assert {gpu for gpu, _ in placements(proc.stdout)} == {"2", "3"}


@pytest.mark.parametrize(
    "how",
    ["empty_visible_devices", "device_cpu", "device_cpu_equals", "device_cpu_with_gpus", "none_listed",
     "no_nvidia_smi"],
)  # fmt: skip
def test_without_gpus_for_the_runs_nothing_is_pinned_and_jobs_stays_one(
    how, tmp_path, four_gpus, path_without_nvidia_smi
):
    extra, env, path_first, path = [], {}, four_gpus, None
    if how == "empty_visible_devices":
        env = {"CUDA_VISIBLE_DEVICES": ""}
    elif how == "device_cpu":
        extra = ["--", "--device", "cpu"]
    elif how == "device_cpu_equals":
        extra = ["--", "--device=cpu"]
    elif how == "device_cpu_with_gpus":  # GPUS names GPUs, but the runs are told the CPU: none is given
        extra, env = ["--", "--device", "cpu"], {"GPUS": "1 2"}
    elif how == "none_listed":  # the no_gpus fixture's nvidia-smi: "No devices were found"
        path_first = None
    else:
        path_first, path = None, path_without_nvidia_smi
    proc = bench("--dry-run", *extra, cwd=tmp_path, path_first=path_first, path=path, **env)
    assert proc.returncode == 0, proc.stderr
    assert jobs(proc.stdout) == 1
    assert set(placements(proc.stdout)) == {(None, None)}
    assert all("cuda" not in " ".join(cmd) for cmd in commands_of(proc.stdout))  # nor told --device cuda


def test_gpus_may_name_uuids_which_name_no_egl_device(tmp_path, four_gpus):
    proc = bench("--dry-run", cwd=tmp_path, path_first=four_gpus, GPUS=f"{UUIDS[2]} 1")
    assert proc.returncode == 0, proc.stderr
    assert placements(proc.stdout)[:2] == [(UUIDS[2], None), ("1", None)]


def test_an_explicit_jobs_wins_and_the_quick_profile_keeps_two(tmp_path, four_gpus):
    assert jobs(bench("--dry-run", cwd=tmp_path, path_first=four_gpus, JOBS="3").stdout) == 3
    assert jobs(bench("--quick", "--dry-run", "--", "--device", "cpu", cwd=tmp_path, path_first=four_gpus).stdout) == 2
    assert jobs(bench("--quick", "--dry-run", cwd=tmp_path, path_first=four_gpus).stdout) == 4  # GPUs there: theirs


@pytest.mark.parametrize(
    "env, expected",
    [
        ({"GPUS": "5"}, "GPUS names GPU 5, which nvidia-smi -L does not list (0 1 2 3)"),
        ({"GPUS": "1", "CUDA_VISIBLE_DEVICES": "2,3"}, "GPUS names GPU 1, which CUDA_VISIBLE_DEVICES does not list"),
        ({"GPUS": "GPU-nope"}, "GPUS names GPU GPU-nope, which nvidia-smi -L does not list"),
        ({"RUNS_PER_GPU": "0"}, "RUNS_PER_GPU must be a positive integer, got '0'"),
        ({"RUNS_PER_GPU": "two"}, "RUNS_PER_GPU must be a positive integer, got 'two'"),
    ],
)
def test_bad_gpu_settings_are_one_line_and_run_nothing(env, expected, tmp_path, four_gpus):
    proc = bench(cwd=tmp_path, path_first=four_gpus, **env)  # not a dry run: it would start runs
    assert proc.returncode == 2
    assert proc.stderr == f"benchmark.sh: {expected}\n" or (
        proc.stderr.startswith(f"benchmark.sh: {expected}") and proc.stderr.count("\n") == 1
    )
    assert list(tmp_path.iterdir()) == [four_gpus]  # no runs folder


def test_the_pool_gives_each_run_its_slots_gpu_egl_device_and_share_of_the_cores(tmp_path, four_gpus):
    # the interpreter in PYTHON records what each run was told, then stands in for it
    wrapper = tmp_path / "python"
    wrapper.write_text(
        "#!/usr/bin/env bash\n"
        f'[ "$1" = -c ] && exec {sys.executable} "$@"\n'  # benchmark.sh's own question (its cores)
        'echo "$CUDA_VISIBLE_DEVICES ${MUJOCO_EGL_DEVICE_ID:-unset} $OMP_NUM_THREADS ${CUDA_DEVICE_ORDER:-unset}'
        f' ${{@: -2}}" >> {tmp_path / "told.txt"}\n'
        "sleep 0.3\n"
    )
    wrapper.chmod(0o755)
    datasets = "hopper-medium hopper-medium-replay hopper-medium-expert walker2d-medium"
    proc = bench("--no-report", cwd=tmp_path, path_first=four_gpus, PYTHON=str(wrapper), DATASETS=datasets,
                 SEEDS="0 1", MUJOCO_EGL_DEVICE_ID="3", CUDA_DEVICE_ORDER="FASTEST_FIRST")  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "8 runs to do, 0 finished, 4 at once" in proc.stdout
    told = [line.split() for line in (tmp_path / "told.txt").read_text().splitlines()]
    assert len(told) == 8
    # each run: its GPU, numbered as nvidia-smi does; no EGL id (EGL numbers the GPUs its own way); --device cuda
    assert all(gpu in "0123" and egl == "unset" and order == "PCI_BUS_ID" and flags == ["--device", "cuda"]
               for gpu, egl, _, order, *flags in told)  # fmt: skip
    assert {gpu for gpu, *_ in told} == {"0", "1", "2", "3"}
    cores = len(os.sched_getaffinity(0))
    assert {threads for _, _, threads, *_ in told} == {str(max(1, cores // 4))}
    starts = [line for line in proc.stdout.splitlines() if "] start " in line]
    assert [s.rsplit("(GPU ", 1)[1].rstrip(")") for s in starts[:4]] == ["0", "1", "2", "3"]


def test_slurm_quick_profile_has_no_cap_and_the_report_job_asks_for_no_gpu(tmp_path):
    sbatch_args = ("--partition=gpu --gres=gpu:1 --gpus-per-task 1 -G 2 --gpus=1 --mem-per-gpu=8G --time=04:00:00"
                   " --tres-per-task=gres/gpu:1 --tres-per-node gres/gpu:2")  # fmt: skip
    proc = bench("--quick", "--launcher", "slurm", "--dry-run", cwd=tmp_path, SBATCH_ARGS=sbatch_args, SEEDS="0 1 2")
    assert proc.returncode == 0, proc.stderr
    array_line = next(line for line in proc.stdout.splitlines() if line.startswith("# ") and "to submit" in line)
    assert "--array=0-5 " in array_line and sbatch_args in array_line  # every task gets every option, no %cap
    report_line = next(line for line in proc.stdout.splitlines() if line.startswith("# then the report job"))
    assert "--partition=gpu" in report_line and "--time=04:00:00" in report_line
    for gpu_option in ("--gres", "--gpus", "-G", "--mem-per-gpu", "gpu:1", "--tres-per", "gres/gpu"):
        assert gpu_option not in report_line.split("--output")[1], report_line


def test_report_sbatch_args_replace_the_report_jobs_options(tmp_path):
    """Where a GPU partition refuses a job that asks for no GPU, the report job goes elsewhere."""
    for how in (["--report-sbatch-args", "--partition=cpu --account=lab"], []):
        proc = bench("--launcher", "slurm", "--dry-run", *how, cwd=tmp_path, SBATCH_ARGS="--partition=gpu --gres=gpu:1",
                     REPORT_SBATCH_ARGS="--partition=cpu --account=lab")  # fmt: skip
        assert proc.returncode == 0, proc.stderr
        report_line = next(line for line in proc.stdout.splitlines() if line.startswith("# then the report job"))
        options = report_line.split("--output=")[1].split(" ", 1)[1]
        assert options == "--partition=cpu --account=lab <the script above> report", report_line
    proc = bench("--launcher", "slurm", "--dry-run", cwd=tmp_path, SBATCH_ARGS="--partition=gpu", REPORT_SBATCH_ARGS="")
    report_line = next(line for line in proc.stdout.splitlines() if line.startswith("# then the report job"))
    assert report_line.endswith("report_%j.out  <the script above> report"), report_line  # empty: none at all


def slurm_commands(stdout):
    """The run commands of a SLURM dry run's batch script (its RUN_CMDS), as argument lists."""
    script = stdout.split("RUN_CMDS=(\n", 1)[1].split("\n)\n", 1)[0]
    return [shlex.split(shlex.split(line)[0]) for line in script.splitlines()]


@pytest.mark.parametrize(
    "sbatch_args, extra, device",
    [
        ("--partition=gpu --gres=gpu:1", [], "cuda"),  # GPUs asked for: the runs are told to use them
        ("--gpus-per-task 1", [], "cuda"),
        ("-G 1", [], "cuda"),
        ("--tres-per-task=gres/gpu:1", [], "cuda"),
        ("--gres=gpu:a100:1", ["--", "--device", "cpu"], "cpu"),  # a --device after -- wins
        ("--partition=gpu --gres=tmp:10G", [], None),  # no GPU asked for: the scripts' default
        ("", [], None),
    ],
)
def test_slurm_tasks_that_ask_for_a_gpu_are_told_device_cuda(sbatch_args, extra, device, tmp_path):
    proc = bench("--launcher", "slurm", "--dry-run", *extra, cwd=tmp_path, SBATCH_ARGS=sbatch_args, SEEDS="0 1")
    assert proc.returncode == 0, proc.stderr
    cmds = slurm_commands(proc.stdout)
    assert len(cmds) == 2 * 11
    for cmd in cmds:
        devices = [cmd[i + 1] for i, word in enumerate(cmd) if word == "--device"]
        assert devices == ([device] if device else []), cmd


@pytest.mark.parametrize("device", ["--device=cuda:1", "cuda:3"])
def test_a_cuda_ordinal_past_0_for_runs_pinned_to_one_gpu_is_one_line(device, tmp_path, four_gpus):
    extra = ["--", device] if device.startswith("--") else ["--", "--device", device]
    proc = bench(*extra, cwd=tmp_path, path_first=four_gpus)  # not a dry run: it would start runs
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert proc.stderr.startswith(f"benchmark.sh: --device {device.removeprefix('--device=')} after --: each run")
    assert "GPUS" in proc.stderr and list(tmp_path.iterdir()) == [four_gpus]
    proc = bench("--dry-run", "--", "--device", "cuda:0", cwd=tmp_path, path_first=four_gpus)  # cuda:0 is its GPU
    assert proc.returncode == 0 and all(cmd[-2:] == ["--device", "cuda:0"] for cmd in commands_of(proc.stdout))


@pytest.mark.slow  # a pytest session of its own, over the benchmark.sh and GPU test files
def test_the_benchmark_and_gpu_tests_pass_on_a_gpu_box(tmp_path):
    """A machine with one GPU: nvidia-smi lists it and CUDA_VISIBLE_DEVICES=0 is exported. Tests that are not
    about GPUs still see none (conftest's no_gpus); those about GPUs set their own."""
    fake = tmp_path / "gpu_box"
    fake.mkdir()
    (fake / "nvidia-smi").write_text(f'#!/bin/sh\necho "GPU 0: NVIDIA H100 80GB HBM3 (UUID: {UUIDS[0]})"\n')
    (fake / "nvidia-smi").chmod(0o755)
    env = {**os.environ, "PATH": f"{fake}{os.pathsep}{os.environ['PATH']}", "CUDA_VISIBLE_DEVICES": "0"}
    files = [str(ROOT / "tests" / f"test_{name}.py") for name in ("benchmark", "gpus", "video", "cuda")]
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", *files, "-q", "-n", "0", "-p", "no:cacheprovider", "-m", "not slow"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-4000:]
    assert " passed" in proc.stdout.splitlines()[-1] and "failed" not in proc.stdout.splitlines()[-1]
