"""Benchmark of bc.py (run by hand, not by pytest): prints numbers and ratios measured in one run.

    python benchmarks/bench_bc.py [path/to/hopper_file.hdf5]

1. grad steps/s of bc.py's training loop vs a bare loop (same net, same batch size, batches made
   beforehand, forward/backward/step only); target ratio >= 0.9.
2. wall-clock of bc.py's 50-episode batched evaluation vs pure simulation of the same number of
   env steps with random actions; target ratio <= 1.3 on Hopper.
3. bc.py's grad steps/s over 6000 steps on the Hopper, Lift and Can files (the shared ones beside
   the Hopper file given), each as a ratio to Hopper's (target >= 0.8), and over its first 1000 steps,
   so a slowdown that builds up during training shows.
"""

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "algos"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import bc  # noqa: E402
from drift import training_drift  # noqa: E402

import common  # noqa: E402

DEFAULT = str(Path(__file__).resolve().parents[2] / "shared" / "datasets" / "hopper_medium_replay.hdf5")


def bare_loop_steps_per_s(actor, obs, act, batch_size, steps):
    optimizer = torch.optim.Adam(actor.parameters(), lr=1e-4, weight_decay=1e-4, fused=True)  # as bc.py
    idx = torch.randint(len(obs), (steps, batch_size))
    batches = [(obs[i], act[i]) for i in idx]  # pre-made, so the loop is forward/backward/step only
    start = time.perf_counter()
    for o, a in batches:
        loss = F.mse_loss(actor(o), a)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    return steps / (time.perf_counter() - start)


def main(path, rounds=20, steps=300):
    data = common.load_dataset(path)
    args = bc.Args(
        dataset=path,
        device="cpu",
        epochs=1,
        steps_per_epoch=steps,
        eval_every=10**9,
        final_eval_episodes=1,
        eval_envs=1,
    )
    obs, act = torch.as_tensor(data.observations), torch.as_tensor(data.actions)
    space = data.make_env().action_space
    ratios, script, bare = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        # short rounds that alternate, so a change of load on the machine hits both loops alike
        for repeat in range(rounds):
            args.run_dir = f"{tmp}/run{repeat}"
            script.append(bc.main(args)["grad_steps_per_s"])
            actor = bc.Actor(
                data.obs_dim,
                data.act_dim,
                args.hidden_dim,
                args.num_layers,
                data.observations.mean(0),
                data.observations.std(0) + 1e-3,
                space.low,
                space.high,
            )
            bare.append(bare_loop_steps_per_s(actor, obs, act, args.batch_size, steps))
            ratios.append(script[-1] / bare[-1])
    print(
        f"\ntraining: bc.py {np.median(script):.0f} grad steps/s, bare loop {np.median(bare):.0f} grad steps/s; "
        f"ratio per round: median {np.median(ratios):.3f}, range {min(ratios):.3f}-{max(ratios):.3f} (target >= 0.9)"
    )

    envs = data.make_envs(50, workers=0)  # the in-process stepping this compares with
    actor.eval()
    start = time.perf_counter()
    returns, _ = bc.evaluate(actor, envs, data, 50, seed=0, device="cpu")
    eval_s = time.perf_counter() - start
    # the same (deterministic) evaluation again, counting the env steps it takes
    counted = {"n": 0}
    original = common.BatchedEnvs.step

    def counting_step(self, actions):
        counted["n"] += int((~self.done).sum())
        return original(self, actions)

    common.BatchedEnvs.step = counting_step
    bc.evaluate(actor, envs, data, 50, seed=0, device="cpu")
    common.BatchedEnvs.step = original
    steps = counted["n"]

    rng = np.random.default_rng(0)
    start = time.perf_counter()
    done_steps = 0
    for env in envs.envs:
        env.reset(seed=0)
    while done_steps < steps:
        for env in envs.envs:
            _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, data.act_dim))
            if terminated or truncated:
                env.reset()
            done_steps += 1
            if done_steps == steps:
                break
    sim_s = time.perf_counter() - start
    print(
        f"evaluation: 50 episodes, {steps} env steps, {eval_s:.2f} s; random-action simulation of "
        f"{steps} steps {sim_s:.2f} s; ratio {eval_s / sim_s:.3f} (target <= 1.3); mean return {returns.mean():.1f}"
    )
    envs.close()

    folder = Path(path).parent
    training_drift(
        bc, [path] + [str(folder / f) for f in ("lift_mg_like.hdf5", "can_mg_like.hdf5") if (folder / f).exists()]
    )


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else DEFAULT)
