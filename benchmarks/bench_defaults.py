"""The defaults chosen by a speed measurement, each against its alternative on this machine (run by hand, not by
pytest): prints numbers and ratios measured in one run, and the CPU with its torch capability.

    python benchmarks/bench_defaults.py [--rounds 5] [--skip-threads]

1. Adam `fused=True` (bc.py, cql.py, dt.py) vs torch's default (on the CPU a loop over the parameters): the
   whole training step of BC (batch 100), DT (batch 64, K = 20, fp32) and CQL (batch 256, Hopper shapes), in
   interleaved rounds.
2. bc.py's `clip_grad_norm_` (dot products) vs `nn.utils.clip_grad_norm_`, inside BC's step.
3. --precision: DT's step in fp32 and bf16, and what `auto` picks (dt.py's `resolve_precision`).
4. Threads: two runs at once (benchmark.sh's JOBS=2 on 2 cores) with `cores / runs` threads each, as
   benchmark.sh sets OMP_NUM_THREADS, vs every run on all the cores; each run a separate process.
5. The evaluation batch: BC's 20 Hopper episodes with 20 envs stepping together vs one at a time.
The evaluation workers on robomimic are measured by bench_eval.py.
"""

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "algos"))
import bc  # noqa: E402
import cql  # noqa: E402
import dt  # noqa: E402

import common  # noqa: E402

HOPPER = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "hopper_medium_replay.hdf5"


def bc_step(data, fused=True, clip=bc.clip_grad_norm_):
    """One BC training step as bc.py takes it (its Actor, Adam, clip), as a function of nothing."""
    args = bc.Args()
    obs, act = torch.as_tensor(data.observations), torch.as_tensor(data.actions)
    low, high = -np.ones(data.act_dim), np.ones(data.act_dim)
    actor = bc.Actor(data.obs_dim, data.act_dim, args.hidden_dim, args.num_layers, obs.mean(0), obs.std(0), low, high)
    optimizer = torch.optim.Adam(actor.parameters(), lr=args.learning_rate, fused=fused)

    def step():
        idx = torch.randint(len(obs), (args.batch_size,))
        loss = F.mse_loss(actor(obs[idx]), act[idx])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        clip(actor if clip is bc.clip_grad_norm_ else actor.parameters(), args.grad_clip)
        optimizer.step()

    return step


def dt_step(data, fused=True, precision="fp32", batch_size=64, K=20):
    """One DT training step as dt.py takes it (window sampling, forward, masked MSE, backward, clip, AdamW)."""
    args = dt.Args()
    tensors = dt.trajectory_tensors(data, 1000.0, torch.device("cpu"))
    rtg, observations, actions, timesteps, traj_end = tensors
    sizes = args.embed_dim, args.num_layers, args.num_heads, args.dropout, args.max_ep_len, args.max_ep_len - 1
    low, high = -np.ones(data.act_dim), np.ones(data.act_dim)
    stats = data.observations.mean(0), data.observations.std(0) + 1e-6
    model = dt.DecisionTransformer(data.obs_dim, data.act_dim, *sizes, *stats, low, high)
    optimizer = torch.optim.AdamW(model.parameters(), lr=args.learning_rate, fused=fused)
    generator = torch.Generator().manual_seed(0)

    def step():
        rows, mask = dt.sample_windows(traj_end, K, batch_size, generator)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
            pred = model(rtg[rows], observations[rows], actions[rows], timesteps[rows])
        loss = dt.action_loss(pred, actions[rows], mask)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(model.parameters(), args.grad_clip)
        optimizer.step()

    return step


def cql_step(data, fused=True, batch_size=256):
    """One CQL update (cql.py's agent, its D4RL defaults), with its four Adams fused or not."""
    args = cql.resolve_benchmark_defaults(cql.Args(batch_size=batch_size, device="cpu"), "d4rl")
    low, high = -np.ones(data.act_dim, np.float32), np.ones(data.act_dim, np.float32)
    agent = cql.CQL(args, data.obs_dim, data.act_dim, np.zeros(data.obs_dim), np.ones(data.obs_dim), low, high, "cpu")
    if not fused:
        for name in ("actor_optimizer", "critic_optimizer", "alpha_optimizer", "alpha_prime_optimizer"):
            optimizer = getattr(agent, name)
            optimizer.defaults["fused"] = False
            for group in optimizer.param_groups:
                group["fused"] = False
    obs, n = torch.as_tensor(data.observations), len(data.observations)
    actions, zeros = torch.as_tensor(data.actions), torch.zeros(n)
    generator = torch.Generator().manual_seed(0)

    def step():
        idx = torch.randint(n - 1, (batch_size,), generator=generator)
        agent.update(obs[idx], actions[idx], zeros[idx], obs[idx + 1], zeros[idx], generator)

    return step


def rate(step, seconds=2.0):
    """Steps per second of `step` over about `seconds`, after 2 warm-up steps."""
    step(), step()
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        step()
        n += 1
    return n / (time.perf_counter() - start)


def compare(title, variants, rounds):
    """Interleaved rounds of each variant (name -> step), so a change of load hits them alike; medians."""
    rates = {name: [] for name in variants}
    for _ in range(rounds):
        for name, step in variants.items():
            rates[name].append(rate(step))
    first = next(iter(variants))
    print(f"{title}:")
    for name, values in rates.items():
        ratio = statistics.median(values) / statistics.median(rates[first])
        print(f"  {name:28s} {statistics.median(values):8.2f} steps/s  ({ratio:.2f}x of {first})")


CHILD = """
import sys, time, torch
sys.path.insert(0, {algos!r}); sys.path.insert(0, {bench!r})
import common
from bench_defaults import bc_step, rate
step = bc_step(common.load_dataset({path!r}))
print(rate(step, {seconds}))
"""


def concurrent_runs(path, runs, threads, seconds=8.0):
    """Steps/s of each of `runs` BC processes training at once with OMP_NUM_THREADS=threads."""
    code = CHILD.format(
        algos=str(Path(bc.__file__).parent), bench=str(Path(__file__).parent), path=str(path), seconds=seconds
    )
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    procs = [
        subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=env) for _ in range(runs)
    ]
    return [float(p.communicate()[0].split()[-1]) for p in procs]


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--dataset", default=str(HOPPER))
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--skip-threads", action="store_true")
    args = parser.parse_args()
    cpu = torch.device("cpu")
    print(
        f"{dt.hardware_name(cpu)}, {os.cpu_count()} cores, torch {torch.__version__}, CPU capability "
        f"{torch.backends.cpu.get_cpu_capability()}, AVX512-BF16 {torch.cpu._is_avx512_bf16_supported()}, "
        f"AMX {torch.cpu._is_amx_tile_supported()}; --precision auto picks {dt.resolve_precision('auto', cpu)}"
    )
    data = common.load_dataset(args.dataset)
    torch.manual_seed(0)
    print(f"in this process: {torch.get_num_threads()} torch threads")
    compare(
        "BC step, batch 100", {"fused Adam": bc_step(data), "default Adam": bc_step(data, fused=False)}, args.rounds
    )
    compare(
        "BC step, gradient clip",
        {
            "bc.py's clip_grad_norm_": bc_step(data),
            "nn.utils.clip_grad_norm_": bc_step(data, clip=nn.utils.clip_grad_norm_),
        },
        args.rounds,
    )
    compare(
        "CQL update, batch 256",
        {"fused Adam": cql_step(data), "default Adam": cql_step(data, fused=False)},
        args.rounds,
    )
    compare(
        "DT step, batch 64, K 20",
        {
            "fused AdamW, fp32": dt_step(data),
            "default AdamW, fp32": dt_step(data, fused=False),
            "fused AdamW, bf16": dt_step(data, precision="bf16"),
        },
        max(args.rounds // 2, 1),
    )

    if not args.skip_threads:
        cores = os.cpu_count()
        print(f"threads: {cores} BC runs at once, each a process (median steps/s of a run over 3 tries):")
        for threads in sorted({1, cores}):
            tries = [statistics.mean(concurrent_runs(args.dataset, cores, threads)) for _ in range(3)]
            print(f"  OMP_NUM_THREADS={threads}: {statistics.median(tries):8.1f} steps/s per run  (tries {tries})")
        alone = {t: statistics.median(concurrent_runs(args.dataset, 1, t)[0] for _ in range(3)) for t in (1, cores)}
        print(f"  one run alone: 1 thread {alone[1]:.1f}, {cores} threads {alone[cores]:.1f} steps/s")

    sizes = bc.Args().hidden_dim, bc.Args().num_layers
    actor = bc.Actor(data.obs_dim, data.act_dim, *sizes, np.zeros(data.obs_dim), np.ones(data.obs_dim), -1, 1)
    print("evaluation batch, BC (an untrained actor), 20 Hopper episodes of up to 1000 steps:")
    for num_envs in (20, 1):
        envs = data.make_envs(num_envs, workers=0)
        start = time.perf_counter()
        returns, _ = bc.evaluate(actor, envs, data, 20, seed=0, device=cpu)
        envs.close()
        print(
            f"  {num_envs:2d} env(s) at a time: {time.perf_counter() - start:6.2f} s (mean return {returns.mean():.1f})"
        )


if __name__ == "__main__":
    main()
