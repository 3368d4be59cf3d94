"""How long a sweep takes here: `benchmark.sh --estimate` hands its run list to this script, which measures
what each distinct run costs on this machine and device, at the sweep's concurrency, and projects the sweep.

    bash benchmark.sh [the sweep's settings] --estimate [-- script flags]      (docs/sweeps.md#how-long-a-sweep-takes)

A measurement is the run's own script and flags, started as the sweep would start it (its interpreter, its
share of the cores, its GPU), into a temporary folder, never the sweep's runs folder. It is stopped once it
has shown its cost: the start-up (imports, data, evaluation envs), the first WARMUP_STEPS gradient steps timed
apart (allocation, autotuning, compilation), then steady steps for TRAIN_WINDOW_S; then a training evaluation
and the final one, each episode played on past an early fall and timed per step, and costed at the episode's
full length (1000 steps on D4RL, the horizon on robomimic). The projection of each run (reporting/cost.py)
puts these together with the run's budget. Runs whose seeds differ, or whose datasets are of one env family,
share one measurement; FBC and FDT take BC's and DT's (the same networks, steps and evaluation, plus a filter).

`estimate.py probe OUT -- SCRIPT FLAGS` is one measurement (what the sweep's interpreter runs); without
`probe` it is the whole estimate.
"""

import argparse
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's reporting and common

WARMUP_STEPS = 3  # the first gradient steps of a run, timed apart from the rate
TRAIN_WINDOW_S = 4.0  # steady training timed for at least this long ...
MIN_STEADY_STEPS = 3  # ... and over at least this many steps
EVAL_WARMUP_STEPS = 2  # the first env steps of an evaluation round, timed apart
EVAL_ROUND_S = 0.5  # a round of episodes is timed for at least this long (or to its full length) ...
MIN_EVAL_STEPS = 5  # ... and over at least this many env steps
PER_GPU_COUNTS = (1, 2, 4)  # runs per GPU tried where RUNS_PER_GPU and JOBS are not given
COST_TWINS = {"fbc": "bc", "fdt": "dt"}  # fbc.py is bc.py plus the filter (diff algos/bc.py algos/fbc.py)
COST_NEUTRAL = ("--seed", "--run-dir", "--top-percent", "--data-fraction", "--reward")  # same cost per step


class Stop(Exception):
    """Raised from the optimizer hook once the training cost is measured: the run goes no further."""


def probe(out: Path, script: str, flags: list[str]) -> None:
    """One measurement: `script` run with `flags` up to its first gradient steps (in this process, through its
    own main), then its evaluations at full episode length; the numbers go to `out` (JSON)."""
    began = time.perf_counter()  # before torch is imported: a run's start-up counts
    import runpy

    import torch
    import tyro
    from torch.optim.optimizer import register_optimizer_step_post_hook

    import common

    g = runpy.run_path(script, run_name="estimate_probe")  # its definitions; its __main__ block does not run
    if not {"Args", "main", "Run", "evaluate_policy"} <= g.keys():
        sys.exit(f"error: {script} is not an algorithm script (no Args, main, Run, evaluate_policy)")
    sweep_args = tyro.cli(g["Args"], args=flags)
    run_dir = out.parent / "run"
    args = tyro.cli(g["Args"], args=[*flags, "--eval-every", str(10**9), "--run-dir", str(run_dir), "--no-track"])
    seen, train, rounds = {}, {}, []

    original_start = g["Run"].start

    def start(self, data, envs, config, policy, state, generator):
        first = original_start(self, data, envs, config, policy, state, generator)
        seen.update(run=self, data=data, envs=envs, policy=policy)
        train.update(t0=time.perf_counter(), steps=0, total=args.epochs * args.steps_per_epoch)
        return first

    g["Run"].start = start

    def synchronized() -> float:  # on a GPU the steps run ahead of the host: wait for them
        if seen["run"].device.type == "cuda":
            torch.cuda.synchronize(seen["run"].device)
        return time.perf_counter()

    def after_step(optimizer, *_):
        counts = train.setdefault("per_optimizer", {})
        counts[id(optimizer)] = n = counts.get(id(optimizer), 0) + 1
        if n <= train["steps"]:  # CQL: one gradient step, four optimizers
            return
        train["steps"] = n
        if n == WARMUP_STEPS:
            train["warm"] = synchronized()
        steady = n - WARMUP_STEPS
        if n == train["total"] or (
            steady >= MIN_STEADY_STEPS and time.perf_counter() - train["warm"] >= TRAIN_WINDOW_S
        ):
            train["end"] = synchronized()
            raise Stop

    register_optimizer_step_post_hook(after_step)
    original_reset, original_step = common.BatchedEnvs.reset, common.BatchedEnvs.step

    def reset(self, seeds):
        t = time.perf_counter()
        obs = original_reset(self, seeds)
        rounds.append({"envs": len(seeds), "reset_s": time.perf_counter() - t, "times": [time.perf_counter()]})
        return obs

    def step(self, actions):
        obs, rewards, _ = original_step(self, actions)
        times = rounds[-1]["times"]
        times.append(time.perf_counter())
        steps = len(times) - 1
        enough = steps >= MIN_EVAL_STEPS and times[-1] - times[0] >= EVAL_ROUND_S
        self.done[:] = enough or steps >= length  # an episode that ended early is played on: its full length costs
        return obs, rewards, self.done.copy()

    try:
        g["main"](args)
    except Stop:
        pass
    run, data, envs, (net,) = seen["run"], seen["data"], seen["envs"], seen["policy"].values()
    length = common.ROBOMIMIC_HORIZON if data.benchmark == "robomimic" else common.D4RL_MAX_EPISODE_STEPS
    common.BatchedEnvs.reset, common.BatchedEnvs.step = reset, step
    evaluations = {}
    for kind, episodes in (("eval", sweep_args.eval_episodes), ("final", sweep_args.final_eval_episodes)):
        rounds.clear()
        g["evaluate_policy"](net, envs, data, episodes, run.eval_seed, run.config, args, run.device)
        evaluations[kind] = sum(round_seconds(r, length) for r in rounds)
    t = time.perf_counter()
    envs.close()
    closed = time.perf_counter() - t

    steps, t0, end = train["steps"], train["t0"], train["end"]
    if steps > WARMUP_STEPS + 1:  # the rate from the steady steps, the first ones' excess apart
        rate = (steps - WARMUP_STEPS) / (end - train["warm"])
    else:
        rate = steps / (end - t0)
    result = {
        "script": Path(script).stem,
        "dataset": data.name,
        "benchmark": data.benchmark,
        "episode_length": length,
        "hardware": g["hardware_name"](run.device),
        "device": str(run.device),
        "threads": torch.get_num_threads(),
        "load_s": t0 - began + closed,
        "grad_steps_per_s": rate,
        "warmup_extra_s": max((end - t0) - steps / rate, 0.0),
        "steps_measured": steps,
        "eval_s": evaluations["eval"],
        "final_eval_s": evaluations["final"],
        "budget": {k: getattr(sweep_args, k) for k in ("epochs", "steps_per_epoch", "eval_every")},
        "eval_envs": envs.num_envs,
        "eval_workers": len(envs.workers),
    }
    out.write_text(json.dumps(result, indent=2))


def round_seconds(r: dict, length: int) -> float:
    """A round of episodes at full length: its reset, its first env steps as measured, the others at the rate
    of the later ones (each a forward pass for every env and a step of each)."""
    gaps = [b - a for a, b in zip(r["times"], r["times"][1:])]
    first, later = gaps[:EVAL_WARMUP_STEPS], gaps[EVAL_WARMUP_STEPS:] or gaps
    return r["reset_s"] + sum(first) + (length - len(first)) * sum(later) / len(later)


# ---------------------------------------------------------------------------------------------------------------------
# The estimate: the run list grouped by cost, each group measured once at the sweep's concurrency, the projection
# ---------------------------------------------------------------------------------------------------------------------


def option(words: list[str], flag: str, default=None):
    """The last value of `flag` in a command's words (`--flag v` or `--flag=v`)."""
    value = default
    for i, word in enumerate(words):
        if word == flag and i + 1 < len(words):
            value = words[i + 1]
        elif word.startswith(flag + "="):
            value = word.split("=", 1)[1]
    return value


def family(dataset: str) -> str:
    """The env family a dataset belongs to: hopper-medium, hopper_medium_replay.hdf5, mujoco/hopper/medium-v0 ->
    hopper; lift-mg-dense -> lift."""
    name = Path(dataset).stem if dataset.endswith((".hdf5", ".h5")) else dataset
    words = [w for w in re.split(r"[/_-]", name.lower()) if w and w not in ("mujoco", "d4rl")]
    return words[0] if words else name


def cost_key(words: list[str]) -> tuple:
    """What decides a run's cost: its algorithm (FBC and FDT as BC and DT), its dataset's env family and its
    flags, less those that only choose the seed, the folder or which data it trains on."""
    algo = Path(words[1]).stem
    flags, skip = [], False
    for i, word in enumerate(words[2:]):
        if skip:
            skip = False
            continue
        name = word.split("=", 1)[0]
        if name in (*COST_NEUTRAL, "--dataset"):
            skip = "=" not in word
            continue
        flags.append(word)
    return COST_TWINS.get(algo, algo), family(option(words, "--dataset", "")), tuple(flags)


def run_rows(commands: list[str]) -> list[dict]:
    """One dict per run of the list: its command's words, folder, algorithm, dataset, setting and cost key."""
    rows = []
    for command in commands:
        words = shlex.split(command)
        run_dir = option(words, "--run-dir")
        name = Path(run_dir).name
        parts = name.split("__")
        rows.append(
            {
                "words": words,
                "run_dir": run_dir,
                "algo": Path(words[1]).stem,
                "dataset": parts[1] if len(parts) > 2 else option(words, "--dataset"),
                "setting": parts[2] if len(parts) > 3 else "",
                "key": cost_key(words),
            }
        )
    return rows


def cpu_model() -> str:
    """This machine's CPU, with the widest vector unit it has (what bf16 and matmuls run on)."""
    name, flags = "unknown CPU", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
            elif line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    widest = (("amx_tile", "AMX"), ("avx512f", "AVX-512"), ("avx2", "AVX2"))
    isa = next((label for flag, label in widest if flag in flags), "")
    cores = len(os.sched_getaffinity(0))
    return f"{name}, {cores} cores" + (f", {isa}" if isa else "")


def measure(groups: dict, at_once: int, gpus: list[str], python: str, threads: int, tmp: Path, label: str) -> dict:
    """Each group's first run measured (`probe`), `at_once` at a time, in slots placed as benchmark.sh places runs
    (its share of the cores and threads, its GPU). While real measurements remain running and none is left to
    start, the free slots run copies of one, so that every measurement shares the machine as in the sweep."""
    cpus = sorted(os.sched_getaffinity(0))
    per_slot = min(len(cpus) // at_once, threads)  # 0: more runs than cores, none pinned (as benchmark.sh does)
    queue, running, results, done = list(groups), {}, {}, 0
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_EGL_DEVICE_ID"}
    env.update(PYTHONUNBUFFERED="1", WANDB_MODE="disabled", CUDA_DEVICE_ORDER="PCI_BUS_ID")
    if at_once > 1 or threads < len(cpus):
        env.setdefault("OMP_NUM_THREADS", str(threads))

    def launch(slot: int, key, real: bool):
        folder = Path(tempfile.mkdtemp(dir=tmp))
        words = groups[key][0]["words"]
        slot_env = dict(env)
        if gpus:
            slot_env["CUDA_VISIBLE_DEVICES"] = gpus[slot % len(gpus)]
        share = cpus[slot * per_slot : (slot + 1) * per_slot] if (at_once > 1 or threads < len(cpus)) else []
        share = share if per_slot else []
        command = [python, __file__, "probe", str(folder / "result.json"), "--", *words[1:]]
        log = open(folder / "log.txt", "w")
        process = subprocess.Popen(
            command,
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=slot_env,
            start_new_session=True,  # its evaluation workers too are stopped with it
            preexec_fn=(lambda: os.sched_setaffinity(0, share)) if share else None,
        )
        running[slot] = (process, key, real, folder, log)

    try:
        while queue or any(real for _, _, real, _, _ in running.values()):
            for slot in range(at_once):
                if slot in running:
                    continue
                if queue:
                    launch(slot, queue.pop(0), True)
                elif any(real for _, _, real, _, _ in running.values()):
                    launch(slot, next(iter(groups)), False)  # keeps the machine as busy as the sweep
            time.sleep(0.1)
            for slot, (process, key, real, folder, log) in list(running.items()):
                if process.poll() is None:
                    continue
                del running[slot]
                log.close()
                if not real:
                    continue
                if process.returncode != 0 or not (folder / "result.json").exists():
                    lines = (folder / "log.txt").read_text(errors="replace").strip().splitlines() or ["(no output)"]
                    run = groups[key][0]["run_dir"]
                    sys.exit(f"error: measuring {run}'s command failed (exit {process.returncode}): {lines[-1]}")
                results[key] = json.loads((folder / "result.json").read_text())
                done += 1
                print(f"[{time.strftime('%H:%M:%S')}] {progress_line(done, len(groups), key, results[key], label)}")
    finally:
        for process, _, _, _, log in running.values():
            try:
                os.killpg(process.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            process.wait()
            log.close()
    return results


def progress_line(done: int, total: int, key, m: dict, label: str) -> str:
    algo, fam, _ = key
    return (
        f"measured {done}/{total}: {algo} on {fam} ({m['dataset']}, {label}, {m['device']}, {m['threads']} threads): "
        f"{m['grad_steps_per_s']:.3g} grad steps/s after {WARMUP_STEPS} warm-up steps (+{m['warmup_extra_s']:.1f} s), "
        f"evaluation {m['eval_s']:.1f} s, final {m['final_eval_s']:.1f} s at {m['episode_length']} steps an "
        f"episode, load {m['load_s']:.1f} s"
    )


def slurm_setting(sbatch_args: str, names: tuple[str, ...], default: str) -> str:
    """The last value of an sbatch option in SBATCH_ARGS (`--time=1:00:00`, `--time 1:00:00`, `-t 60`)."""
    words, value = shlex.split(sbatch_args), default
    for i, word in enumerate(words):
        for name in names:
            if word == name and i + 1 < len(words):
                value = words[i + 1]
            elif word.startswith(name + "=") and name.startswith("--"):
                value = word.split("=", 1)[1]
            elif len(name) == 2 and word.startswith(name) and len(word) > 2 and not name.startswith("--"):
                value = word[2:]
    return value


def main(argv: list[str]) -> None:
    from reporting import cost

    parser = argparse.ArgumentParser(description="benchmark.sh --estimate: what the sweep costs here")
    parser.add_argument("--python", default=sys.executable, help="the sweep's interpreter (PYTHON)")
    parser.add_argument("--results", required=True, help="where estimate.json goes (the sweep's RESULTS)")
    parser.add_argument("--profile", default="paper")
    parser.add_argument("--launcher", default="local")
    parser.add_argument("--jobs", type=int, required=True, help="runs at once (SLURM: the array's cap, 0 none)")
    parser.add_argument("--gpus", default="", help="the GPUs the runs are spread over")
    parser.add_argument("--per-gpu-given", default="", help="empty: neither RUNS_PER_GPU nor JOBS was given")
    parser.add_argument("--sbatch-args", default="")
    parser.add_argument("--skipped", type=int, default=0, help="runs of the sweep finished already")
    parser.add_argument("commands", nargs="*", help="the run list: one command per run")
    opts = parser.parse_args(argv)
    rows = run_rows(opts.commands)
    if not rows:
        print(f"estimate: nothing to run ({opts.skipped} runs of the sweep finished already)")
        return
    groups = {}
    for row in rows:
        groups.setdefault(row["key"], []).append(row)
    gpus = opts.gpus.split()
    cores = len(os.sched_getaffinity(0))
    machine = cpu_model()
    if opts.launcher == "slurm":  # each task alone on its own CPUs
        task_cpus = int(slurm_setting(opts.sbatch_args, ("--cpus-per-task", "-c"), "4"))
        plans = {"slurm": (1, min(task_cpus, cores))}
    elif gpus and not opts.per_gpu_given:
        plans = {r: (len(gpus) * r, max(cores // (len(gpus) * r), 1)) for r in PER_GPU_COUNTS}
    else:
        plans = {"local": (opts.jobs, max(cores // opts.jobs, 1) if opts.jobs > 1 else cores)}
    print(
        f"estimate: {len(rows)} runs to do ({opts.skipped} finished), {len(groups)} distinct to measure, on {machine}"
        + (f" and GPUs {' '.join(gpus)}" if gpus else "")
        + f"; runs at once: {', '.join(str(j) for j, _ in plans.values())}"
    )
    tmp = Path(tempfile.mkdtemp(prefix="benchmark-estimate-"))
    signal.signal(signal.SIGTERM, lambda *_: sys.exit("benchmark.sh --estimate: stopped; nothing was written"))
    try:
        measured = {}
        for plan, (at_once, threads) in plans.items():
            label = f"{at_once} at once" + (f", RUNS_PER_GPU={plan}" if isinstance(plan, int) else "")
            measured[plan] = measure(groups, at_once, gpus, opts.python, threads, tmp, label)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    estimate = cost.sweep_estimate(
        rows,
        groups,
        measured,
        plans,
        launcher=opts.launcher,
        jobs=opts.jobs,
        gpus=gpus,
        machine=machine,
        profile=opts.profile,
        skipped=opts.skipped,
        time_limit=slurm_setting(opts.sbatch_args, ("--time", "-t"), cost.SLURM_DEFAULT_TIME),
    )
    print(cost.estimate_text(estimate))
    results = Path(opts.results)
    results.mkdir(parents=True, exist_ok=True)
    tmp_json = results / "estimate.json.tmp"
    tmp_json.write_text(json.dumps(estimate, indent=2))
    os.replace(tmp_json, results / "estimate.json")
    print(f"-> {results / 'estimate.json'}")


if __name__ == "__main__":
    if sys.argv[1:2] == ["probe"]:
        out, separator, script, *flags = sys.argv[2:]
        assert separator == "--", "estimate.py probe OUT -- SCRIPT FLAGS"
        probe(Path(out), script, flags)
    else:
        try:
            main(sys.argv[1:])
        except KeyboardInterrupt:
            sys.exit("benchmark.sh --estimate: interrupted; nothing was written")
