"""Cost of the flow world model's training work vs N modes and K steps, and its growth exponents.

One training pass of ``model/flow_world_model.py`` as ``train/module.py`` runs it: the condition h_n projected
once, L_flow (one network evaluation), the K-step rollout (K evaluations), the stability S_n under no_grad,
and the backward of L_rec + L_flow. The sizes are the world model's defaults (width 128, 2 layers) on a
latent of Ns = 16 tokens of D = 128 and B = 8 samples, so a row of the (B*M)-batch is one sample-mode.
The configurations are measured round-robin, ``--repeats`` times each, so drifts of the machine hit all alike;
the figures are medians.

Printed: a table of ms per pass and us per (row, network evaluation) (on a GPU also the peak memory), then
the growth exponents p of time ~ (K + 1)^p (N = 64) and time ~ N^p (K = 5, N from 6 to 256): 1.0 is linear;
the exponent in N is printed last.

Usage: python bench/bench_rollout.py [--batch 8] [--modes 6 64 256] [--steps 1 3 5 10] [--repeats 3]
       [--forward-only] [--device cpu]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import time

import torch

from dynflowdrive.config import WorldModelConfig
from dynflowdrive.model.flow_world_model import FlowWorldModel

TOKENS, WIDTH, FUTURE = 16, 128, 6  # Ns, D and T of the default planner (the synthetic world)


def one_pass(model: FlowWorldModel, z_t: torch.Tensor, z_next: torch.Tensor, trajectories: torch.Tensor,
             backward: bool) -> None:
    """Condition once, L_flow, the rollout, S_n; then the backward of L_rec + L_flow (module._world_terms)."""
    with torch.set_grad_enabled(backward):
        condition = model.condition(z_t, trajectories)
        flow = model.flow_loss(z_t, z_next, trajectories, condition)  # (B, M)
        rollout = model.rollout(z_t, trajectories, condition)
        with torch.no_grad():
            rollout.stability  # noqa: B018 (the selection reads it)
        reconstruction = (rollout.final - z_next[:, None]).pow(2).mean()
        if backward:
            (reconstruction + flow.mean()).backward()


def exponent(sizes: list[float], times: list[float]) -> float:
    """Least-squares slope of log(time) against log(size)."""
    x = [math.log(s) for s in sizes]
    y = [math.log(t) for t in times]
    mx, my = statistics.fmean(x), statistics.fmean(y)
    return sum((a - mx) * (b - my) for a, b in zip(x, y, strict=True)) / sum((a - mx) ** 2 for a in x)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--modes", type=int, nargs="+", default=[6, 64, 256])
    parser.add_argument("--steps", type=int, nargs="+", default=[1, 3, 5, 10])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--forward-only", action="store_true", help="time the forward pass alone (no backward)")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args()
    device = torch.device(args.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    models = {}
    for k in args.steps:
        torch.manual_seed(0)
        models[k] = FlowWorldModel(WorldModelConfig(kind="flow", num_steps=k), WIDTH, TOKENS, FUTURE).to(device)
    generator = torch.Generator().manual_seed(0)
    z_t = torch.randn(args.batch, TOKENS, WIDTH, generator=generator).to(device)
    z_next = torch.randn(args.batch, TOKENS, WIDTH, generator=generator).to(device)
    trajectories = {m: torch.randn(args.batch, m, FUTURE, 3, generator=generator).to(device) for m in args.modes}
    grid = [(m, k) for m in args.modes for k in args.steps]
    for m, k in grid:  # warm-up: allocator and kernels
        one_pass(models[k], z_t, z_next, trajectories[m], not args.forward_only)
    times: dict[tuple[int, int], list[float]] = {key: [] for key in grid}
    peaks: dict[tuple[int, int], float] = {}
    for _ in range(args.repeats):
        for m, k in grid:
            if device.type == "cuda":
                torch.cuda.reset_peak_memory_stats(device)
            sync()
            start = time.perf_counter()
            one_pass(models[k], z_t, z_next, trajectories[m], not args.forward_only)
            sync()
            times[(m, k)].append(time.perf_counter() - start)
            if device.type == "cuda":
                peaks[(m, k)] = torch.cuda.max_memory_allocated(device) / 2**20
    median = {key: statistics.median(values) for key, values in times.items()}
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads, device {device}; B={args.batch}, Ns={TOKENS}, D={WIDTH}, "
          f"{'forward only' if args.forward_only else 'forward + backward'}, median of {args.repeats}")
    print(f"{'N modes':>8} {'K':>3} {'rows B*N':>9} {'ms / pass':>10} {'us / row / eval':>16}"
          + (f" {'peak MiB':>9}" if peaks else ""))
    for m, k in grid:
        rows, evaluations = args.batch * m, k + 1  # the rollout's K and L_flow's one
        print(f"{m:>8} {k:>3} {rows:>9} {median[(m, k)] * 1000:>10.1f} "
              f"{median[(m, k)] * 1e6 / rows / evaluations:>16.2f}" + (f" {peaks[(m, k)]:>9.0f}" if peaks else ""))
    k_ref = 5 if 5 in args.steps else args.steps[len(args.steps) // 2]
    m_ref = 64 if 64 in args.modes else args.modes[len(args.modes) // 2]
    if len(args.steps) > 1:
        p_k = exponent([k + 1 for k in args.steps], [median[(m_ref, k)] for k in args.steps])
        print(f"growth in K + 1 network evaluations (N = {m_ref}): exponent {p_k:.2f}")
    if len(args.modes) > 1:
        p_m = exponent(args.modes, [median[(m, k_ref)] for m in args.modes])
        print(f"growth in N modes (K = {k_ref}, N {min(args.modes)}-{max(args.modes)}): exponent {p_m:.2f}")


if __name__ == "__main__":
    main()
