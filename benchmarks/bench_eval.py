"""Benchmark of evaluation in worker processes (run by hand, not by pytest): prints numbers and
ratios measured in one run.

    python benchmarks/bench_eval.py [--datasets PATH ...] [--episodes 50] [--workers 0 1 2] [--train-steps 3000]

For each dataset (default: the shared Hopper medium-replay, Lift and Can files) an FBC policy is
trained for `--train-steps` steps, then `--episodes` episodes (50 envs at once, as the scripts do)
are played with the envs stepped in this process (`--eval-workers 0`) and in 1, 2, ... worker
processes; env creation and evaluation are timed separately, and every setting must give the same
returns. A policy this short-trained rarely succeeds on Lift or Can, so their episodes run the
whole 400-step horizon: the most simulation an evaluation can hold. The last line per dataset
projects the time on a node with more cores by Amdahl's law from the 0- and 2-worker times.
"""

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "algos"))
import fbc  # noqa: E402

import common  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared" / "datasets"
DEFAULT = [str(SHARED / f) for f in ("hopper_medium_replay.hdf5", "lift_mg_like.hdf5", "can_mg_like.hdf5")]


def trained_actor(path, steps):
    """An FBC actor after `steps` gradient steps of fbc.py itself (no evaluation during training)."""
    with tempfile.TemporaryDirectory() as tmp:
        args = fbc.Args(
            dataset=path,
            device="cpu",
            epochs=1,
            steps_per_epoch=steps,
            final_eval_episodes=1,
            eval_envs=1,
            eval_workers=0,
            run_dir=f"{tmp}/run",
        )
        fbc.main(args)
        state = torch.load(f"{tmp}/run/checkpoint.pt", weights_only=True)["actor"]
    data = common.load_dataset(path)
    space = data.make_env(check=False).action_space
    actor = fbc.Actor(
        data.obs_dim,
        data.act_dim,
        args.hidden_dim,
        args.num_layers,
        np.zeros(data.obs_dim),
        np.ones(data.obs_dim),
        space.low,
        space.high,
    )
    actor.load_state_dict(state)
    return data, actor


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--datasets", nargs="+", default=DEFAULT)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--train-steps", type=int, default=3000)
    opts = parser.parse_args()
    cpus = len(os.sched_getaffinity(0))
    print(f"{cpus} usable CPUs; torch {torch.__version__}, {torch.get_num_threads()} torch threads")
    for path in opts.datasets:
        data, actor = trained_actor(path, opts.train_steps)
        default = common.default_eval_workers(data.benchmark)
        print(
            f"\n{data.name} ({data.benchmark}): {opts.episodes} episodes, {min(50, opts.episodes)} envs at once, "
            f"default --eval-workers {default}"
        )
        seconds, reference = {}, None
        for workers in sorted(opts.workers, reverse=True):  # workers first: their memory goes when they exit
            start = time.perf_counter()
            envs = data.make_envs(min(50, opts.episodes), workers)
            made = time.perf_counter() - start
            start = time.perf_counter()
            returns, _ = fbc.evaluate(actor, envs, data, opts.episodes, seed=0, device="cpu")
            seconds[workers] = time.perf_counter() - start
            envs.close()
            reference = returns if reference is None else reference
            same = "same returns" if np.array_equal(returns, reference) else "RETURNS DIFFER"
            print(
                f"  {workers} worker(s): envs made in {made:6.2f} s, evaluation {seconds[workers]:7.2f} s "
                f"(mean return {returns.mean():.1f}, {same})"
            )
        for workers in opts.workers:
            ratios = [
                f"{seconds[base] / seconds[workers]:.2f} over {base} worker(s)"
                for base in (0, 1)
                if base in seconds and base != workers
            ]
            if ratios:
                print(f"  {workers} worker(s): speed-up {', '.join(ratios)}")
        if 0 in seconds and 2 in seconds:
            serial = min(max(2 * seconds[2] - seconds[0], 0.0), seconds[0])  # Amdahl: T2 = s + (T0 - s) / 2
            for cores in (8, 16):
                projected = serial + (seconds[0] - serial) / cores
                print(
                    f"  projection for {cores} cores ({cores} workers): {projected:.1f} s, "
                    f"{seconds[0] / projected:.1f}x faster than in-process"
                )


if __name__ == "__main__":
    main()
