"""Load benchmark: time `common.load_dataset` (open + check + parse + sparsify) on a D4RL-size file.

Writes a 2M-transition D4RL-layout file (obs dim 17, act dim 6, like Walker2d; random data,
trajectories of 1000 steps ending in timeouts, one in 8 cut short by a terminal) to a temporary
folder, loads it `--repeats` times and prints the seconds against the target. Exit status 1 if
the best time misses the target.

    python benchmarks/bench_load.py [--transitions 2000000] [--repeats 3] [--target 3.0]

Not collected by pytest (benchmarks/ is outside its testpaths, and no name here starts with test_).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import common  # noqa: E402


def write_file(path: Path, n: int, obs_dim: int = 17, act_dim: int = 6, seed: int = 0) -> int:
    """Write the benchmark file; returns its number of trajectories."""
    rng = np.random.default_rng(seed)
    terminals = np.zeros(n, dtype=bool)
    timeouts = np.zeros(n, dtype=bool)
    start, count = 0, 0
    while start < n:
        length = 1000
        if count % 8 == 7:  # an early fall
            length = int(rng.integers(20, 1000))
        end = min(start + length, n) - 1
        if length < 1000:
            terminals[end] = True
        else:
            timeouts[end] = True
        start, count = end + 1, count + 1
    obs = rng.standard_normal((n + 1, obs_dim), dtype=np.float32)
    with h5py.File(path, "w") as f:
        f.create_dataset("observations", data=obs[:-1])
        f.create_dataset("next_observations", data=obs[1:])
        f.create_dataset("actions", data=rng.uniform(-1, 1, (n, act_dim)).astype(np.float32))
        f.create_dataset("rewards", data=rng.uniform(-1, 5, n).astype(np.float32))
        f.create_dataset("terminals", data=terminals)
        f.create_dataset("timeouts", data=timeouts)
    return count


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--transitions", type=int, default=2_000_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--target", type=float, default=3.0, help="seconds")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="bench_load_") as tmp:
        path = Path(tmp) / "walker2d_bench.hdf5"
        t0 = time.perf_counter()
        trajectories = write_file(path, args.transitions)
        print(
            f"wrote {path.name}: {args.transitions:,} transitions, {trajectories} trajectories, "
            f"{path.stat().st_size / 2**20:.0f} MiB in {time.perf_counter() - t0:.1f} s"
        )
        times = []
        for i in range(args.repeats):
            t0 = time.perf_counter()
            ds = common.load_dataset(str(path))
            times.append(time.perf_counter() - t0)
            assert ds.num_trajectories == trajectories and len(ds.rewards) == args.transitions
            print(f"load_dataset run {i + 1}: {times[-1]:.2f} s")
            del ds
    best = min(times)
    verdict = "OK" if best <= args.target else "TOO SLOW"
    print(
        f"load_dataset (load + parse + sparsify) of {args.transitions:,} transitions: "
        f"best {best:.2f} s, first {times[0]:.2f} s; target <= {args.target:.1f} s: {verdict}"
    )
    return 0 if best <= args.target else 1


if __name__ == "__main__":
    sys.exit(main())
