"""Speed of algos/dt.py: gradient steps/s and batched-evaluation speed-up. Prints numbers; asserts nothing.

    python benchmarks/bench_dt.py [--dataset PATH] [--device cpu|cuda] [--batch-size 512] [--context-len 20]
                             [--run-dir runs/dt__hopper_medium_replay__s0]

1. Gradient steps/s at the paper's config (batch 512, K = 20) of the full training step of dt.py
   (window sampling, forward, masked MSE, backward, clip, AdamW) for our model in fp32 and bf16,
   beside a straightforward `nn.MultiheadAttention` version of the same model (explicit causal mask).
   Each variant is timed `--rounds` times, interleaved, and the median is printed, so that load
   from other processes hits every variant alike.
2. Wall-clock of `--episodes` evaluation episodes with `--episodes` envs stepping together vs one env
   at a time (same model, same seeds), in fp32 and bf16. The model is the trained one of a dt.py or
   fdt.py run given by `--run-dir`, else an untrained one. Prefer a trained one: an untrained policy
   falls within a few dozen steps, while the windows are still short and few envs are left to batch.
3. dt.py's grad steps/s over `--drift-steps` steps on the `--dataset` file and the shared Lift and
   Can files beside it, with the same net (K = 1, robomimic's default; batch `--drift-batch-size`),
   each as a ratio to the first file's (target >= 0.8), and over the first 1000 steps.
"""

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "algos"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import dt  # noqa: E402
from drift import training_drift  # noqa: E402

import common  # noqa: E402


class MHABlock(nn.Module):
    """The same GPT-2 block as dt.Block, with attention through nn.MultiheadAttention and a mask."""

    def __init__(self, embed_dim, num_heads, dropout):
        super().__init__()
        self.ln_1 = nn.LayerNorm(embed_dim)
        self.attn = nn.MultiheadAttention(embed_dim, num_heads, dropout=dropout, batch_first=True)
        self.resid_drop = nn.Dropout(dropout)
        self.ln_2 = nn.LayerNorm(embed_dim)
        self.mlp = nn.Sequential(
            nn.Linear(embed_dim, 4 * embed_dim), nn.ReLU(), nn.Linear(4 * embed_dim, embed_dim), nn.Dropout(dropout)
        )

    def forward(self, x):  # (B, L, C)
        L = x.shape[1]
        causal = torch.triu(torch.ones(L, L, dtype=torch.bool, device=x.device), diagonal=1)  # True = masked
        h = self.ln_1(x)
        x = x + self.resid_drop(self.attn(h, h, h, attn_mask=causal, need_weights=False)[0])
        return x + self.mlp(self.ln_2(x))


def build(data, kind, device, config=None):
    """The paper's DT (or the model of a run's config.json), untrained."""
    c = {
        "embed_dim": 128,
        "num_layers": 3,
        "num_heads": 1,
        "dropout": 0.1,
        "max_ep_len": 1000,
        "last_timestep": 999,
        **(config or {}),
    }
    model = dt.DecisionTransformer(
        data.obs_dim,
        data.act_dim,
        c["embed_dim"],
        c["num_layers"],
        c["num_heads"],
        c["dropout"],
        c["max_ep_len"],
        c["last_timestep"],
        data.observations.mean(0),
        data.observations.std(0) + 1e-6,  # as dt.py
        -np.ones(data.act_dim, dtype=np.float32),
        np.ones(data.act_dim, dtype=np.float32),
    )
    if kind == "mha":
        model.blocks = nn.ModuleList(
            [MHABlock(c["embed_dim"], c["num_heads"], c["dropout"]) for _ in range(c["num_layers"])]
        )
    return model.to(device)


def steps_per_s(model, tensors, K, batch_size, precision, steps, device):
    """Full dt.py training steps per wall-clock second and per CPU second of this process (after one
    untimed step); on a shared machine the second is the steadier."""
    rtg, observations, actions, timesteps, traj_end = tensors
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=1e-4, fused=True)
    generator = torch.Generator(device=device).manual_seed(0)
    model.train()
    for i in range(steps + 1):
        if i == 1:
            if device.type == "cuda":
                torch.cuda.synchronize()
            t0, cpu0 = time.perf_counter(), time.process_time()
        rows, mask = dt.sample_windows(traj_end, K, batch_size, generator)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
            pred = model(rtg[rows], observations[rows], actions[rows], timesteps[rows])
        loss = dt.action_loss(pred, actions[rows], mask)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(model.parameters(), 0.25)
        optimizer.step()
    loss.item()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return steps / (time.perf_counter() - t0), steps / (time.process_time() - cpu0)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--dataset",
        default=str(Path(__file__).resolve().parents[2] / "shared" / "datasets" / "hopper_medium_replay.hdf5"),
    )
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--batch-size", type=int, default=512)
    parser.add_argument("--context-len", type=int, default=20)
    parser.add_argument("--steps", type=int, default=3, help="timed gradient steps per round")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved timing rounds per variant")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--skip-eval", action="store_true")
    parser.add_argument("--skip-train", action="store_true")
    parser.add_argument("--run-dir", help="a dt.py/fdt.py run folder: evaluate its trained model (and use its dataset)")
    parser.add_argument("--skip-drift", action="store_true")
    parser.add_argument("--drift-steps", type=int, default=6000)
    parser.add_argument("--drift-batch-size", type=int, default=64)
    args = parser.parse_args()
    device, K = torch.device(args.device), args.context_len
    torch.manual_seed(0)

    config = json.loads((Path(args.run_dir) / "config.json").read_text()) if args.run_dir else None
    data = common.load_dataset(config["dataset"], env=config["env"]) if config else common.load_dataset(args.dataset)
    tensors = dt.trajectory_tensors(data, 1000.0 if data.benchmark == "d4rl" else 1.0, device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu ({torch.get_num_threads()} threads)"
    print(f"{data.name} on {name}, batch {args.batch_size}, K {K}, torch {torch.__version__}")
    print(f"{capability(device)}; dt.py's --precision auto picks {dt.resolve_precision('auto', device)} here")
    if not args.skip_train:
        train_speed(data, tensors, K, args, device)
    if not args.skip_eval:
        eval_speed(data, K, args, config, device)
    if not args.skip_drift:
        folder = Path(args.dataset).parent
        paths = [args.dataset] + [
            str(folder / f) for f in ("lift_mg_like.hdf5", "can_mg_like.hdf5") if (folder / f).exists()
        ]
        training_drift(
            dt, paths, steps=args.drift_steps, context_len=1, batch_size=args.drift_batch_size, device=args.device
        )


def capability(device) -> str:
    """What decides whether bf16 is native: the GPU's compute capability, or the CPU's model and vector units."""
    if device.type == "cuda":
        return f"{torch.cuda.get_device_name(device)}, compute capability {torch.cuda.get_device_capability(device)}"
    return (
        f"{dt.hardware_name(device)}, torch CPU capability {torch.backends.cpu.get_cpu_capability()}, "
        f"AVX512-BF16 {torch.cpu._is_avx512_bf16_supported()}, AMX {torch.cpu._is_amx_tile_supported()}"
    )


def train_speed(data, tensors, K, args, device):
    variants = [(k, p) for k in ("ours", "mha") for p in ("fp32", "bf16")]
    models = {v: build(data, v[0], device) for v in variants}
    print(
        f"params: ours {sum(p.numel() for p in models[variants[0]].parameters())}, "
        f"mha {sum(p.numel() for p in models[variants[2]].parameters())}"
    )
    timings = {v: [] for v in variants}
    for _ in range(args.rounds):
        for v in variants:
            timings[v].append(steps_per_s(models[v], tensors, K, args.batch_size, v[1], args.steps, device))
    for i, clock in enumerate(("wall-clock", "CPU")):
        median = {v: statistics.median(t[i] for t in ts) for v, ts in timings.items()}
        print(f"grad steps per {clock} second (median of {args.rounds} rounds):")
        for v in variants:
            print(f"  {v[0]:4s} {v[1]}: {median[v]:7.3f}  (rounds: {', '.join(f'{t[i]:.3f}' for t in timings[v])})")
        print(
            f"  ours fp32 / mha fp32: {median['ours', 'fp32'] / median['mha', 'fp32']:.2f}x   "
            f"ours bf16 / ours fp32: {median['ours', 'bf16'] / median['ours', 'fp32']:.2f}x   "
            f"mha bf16 / mha fp32: {median['mha', 'bf16'] / median['mha', 'fp32']:.2f}x"
        )


def eval_speed(data, K, args, config, device):
    torch.manual_seed(0)
    model = build(data, "ours", device, config)
    if config:
        checkpoint = torch.load(Path(args.run_dir) / "checkpoint.pt", map_location=device, weights_only=True)
        model.load_state_dict(checkpoint["model"])
        K, target, scale = config["context_len"], config["target_return"][0], config["rtg_scale"]
        print(f"evaluation of the trained model of {args.run_dir} (after epoch {checkpoint['epoch']}), K {K}")
    else:
        target = (
            dt.D4RL_TARGET_RETURNS[data.env_id.split("-")[0]]
            if data.benchmark == "d4rl"
            else dt.ROBOMIMIC_TARGET_RETURN
        )
        scale = 1000.0 if data.benchmark == "d4rl" else 1.0
        print("evaluation of an untrained model (pass --run-dir for a trained one)")
    for precision in ("fp32", "bf16"):
        wall = {}
        for num_envs in (args.episodes, 1):
            envs = data.make_envs(num_envs, workers=0)  # batching alone, without worker processes
            t0 = time.perf_counter()
            returns, _ = dt.evaluate(model, envs, data, args.episodes, 0, target, scale, K, device, precision)
            wall[num_envs] = time.perf_counter() - t0
            envs.close()
            print(
                f"  {precision}: {args.episodes} episodes with {num_envs:2d} env(s) at a time: {wall[num_envs]:7.2f} s "
                f"(mean return {returns.mean():.1f})"
            )
        print(f"  {precision}: batched / one at a time: {wall[1] / wall[args.episodes]:.1f}x faster")


if __name__ == "__main__":
    main()
