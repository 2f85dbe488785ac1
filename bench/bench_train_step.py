"""Training step time (forward + backward + AdamW step) of variants, their ratio and where the time goes.

By default: the sizes of experiment=VARIANT on the synthetic world, a fake batch of 8
samples with 6 cameras of 64 x 112 (tests/fakes.py) or the first samples of a stored world (``--data``), on
whatever device torch picks. The VAE-feature variants get the small default VAE built untrained from the seed
(``world_model.vae_path: ""``): the compute of a pretrained one. Latents are cached per sample (the realistic
training path, ``world_model.cache_latents``; the warm-up step encodes them); ``--no-cache`` encodes every step.
The variants alternate step by step, so drifts of the machine hit both alike; the figures are medians.

Then, unless ``--breakdown-steps 0``, a few more steps per variant with every stage timed on its own
(backbone, scene encoder, decoder, VAE features, the flow's condition / L_flow / rollout, selection, the rest of
the forward, backward, optimiser); with ``--flops`` the floating-point operations of one step per variant
(torch.utils.flop_counter: matmuls, convolutions, attention), a ratio no load on the machine can change; with
``--sync-debug`` (GPU) the host-device synchronisations of one step; with ``--profile`` the torch.profiler
table of the last variant. The step-time ratio of the last variant to the first is printed last.

A variant is a config name, optionally with overrides of its own after ``+`` signs
(``dynflowdrive+world_model.features=grid``). With ``model.trunk`` (a frozen trunk) the batch's trunk features
are cached first, as a training run does for its split; with ``warp_source: pixels`` so are the teacher-forced
trajectories' warped cameras (model/latent_store.py), unless the variant's name ends in ``@computed``.

Usage: PYTHONPATH=. python bench/bench_train_step.py [--steps 10] [--variants vanilla dfd_recommended]
       [--no-cache] [--batch 8] [--data DIR] [--set KEY=VALUE ...] [--flops] [--profile]
       [--device cuda --bf16 --channels-last --sync-debug]
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import time
import warnings
from collections import Counter, defaultdict
from unittest import mock

import torch

import dynflowdrive.model.world_interface as world_namespace
import dynflowdrive.train.world_terms as module_namespace
from common import (
    CACHED,
    build_module,
    fill_counterfactuals,
    fill_trunk,
    fill_warped_starts,
    machine,
    make_batch,
    synchronizer,
)
from dynflowdrive.flow.euler import FlowRollout
from dynflowdrive.train.module import PlannerModule
from dynflowdrive.train.schedule import adamw

STAGES = ("backbone", "scene encoder", "decoder", "VAE features", "flow: condition h_n", "flow: L_flow",
          "flow rollout", "selection", "losses and the rest", "backward", "optimiser step")


class Stopwatch:
    """Accumulates wall time per label of wrapped callables (synchronising a GPU around each)."""

    def __init__(self, sync) -> None:
        self.sync = sync
        self.seconds: dict[str, float] = defaultdict(float)

    def timed(self, function, label: str):
        def wrapper(*args, **kwargs):
            self.sync()
            start = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                self.sync()
                self.seconds[label] += time.perf_counter() - start
        return wrapper

    def patches(self, module: PlannerModule) -> contextlib.ExitStack:
        """Wrap the stages of one training step of ``module``; undone when the stack closes."""
        stack = contextlib.ExitStack()

        def wrap(owner, name: str, label: str) -> None:
            stack.enter_context(mock.patch.object(owner, name, self.timed(getattr(owner, name), label)))

        planner = module.planner
        wrap(planner.encoder.backbone, "forward", "backbone")
        wrap(planner.encoder, "forward", "encoder")  # minus the backbone: the scene encoder
        wrap(planner.decoder, "forward", "decoder")
        for name in ("closest_mode", "trajectory_error", "selection_criterion", "winner_mode"):
            wrap(module_namespace, name, "selection")
        if module.world_model is not None:
            wrap(world_namespace, "world_latents", "VAE features")
        if hasattr(module.world_model, "rollout"):
            wrap(module.world_model, "condition", "flow: condition h_n")
            wrap(module.world_model, "flow_loss", "flow: L_flow")
            wrap(module.world_model, "rollout", "flow rollout")
            stability = property(self.timed(FlowRollout.stability.fget, "selection"))  # S_n, read by the selection
            stack.enter_context(mock.patch.object(FlowRollout, "stability", stability))
        return stack


def interleaved_steps(runs: list[tuple], warmup: int, steps: int, autocast: bool, sync) -> None:
    """Alternate one training step of each (module, optimizer, batch, times) run, ``warmup + steps`` rounds,
    appending the timed rounds' seconds to each run's ``times``: every variant sees the same machine load."""
    for step in range(warmup + steps):
        for module, optimizer, batch, times in runs:
            sync()
            start = time.perf_counter()
            train_step(module, optimizer, batch, autocast)
            sync()
            if step >= warmup:
                times.append(time.perf_counter() - start)


def train_step(module: PlannerModule, optimizer: torch.optim.Optimizer, batch, autocast: bool,
               watch: Stopwatch | None = None) -> None:
    """One optimiser step on ``batch``; with a stopwatch, forward, backward and optimiser are timed apart."""
    device_type = batch.images.device.type
    sync = watch.sync if watch else (lambda: None)
    start = time.perf_counter()
    with torch.autocast(device_type, dtype=torch.bfloat16, enabled=autocast):
        loss = module._losses(batch)[1]["loss"]
    sync()
    forward = time.perf_counter()
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    sync()
    backward = time.perf_counter()
    optimizer.step()
    sync()
    if watch:
        watch.seconds["forward"] += forward - start
        watch.seconds["backward"] += backward - forward
        watch.seconds["optimiser step"] += time.perf_counter() - backward


def breakdown(module: PlannerModule, optimizer, batch, steps: int, autocast: bool, sync) -> dict[str, float]:
    """Mean seconds per step of every stage over ``steps`` instrumented steps."""
    watch = Stopwatch(sync)
    with watch.patches(module):
        for _ in range(steps):
            train_step(module, optimizer, batch, autocast, watch)
    mean = {label: value / steps for label, value in watch.seconds.items()}
    mean["scene encoder"] = mean.pop("encoder") - mean["backbone"]
    known = ("backbone", "scene encoder", "decoder", "VAE features", "flow: condition h_n", "flow: L_flow",
             "flow rollout", "selection")
    mean["losses and the rest"] = mean["forward"] - sum(mean.get(label, 0.0) for label in known)
    mean["total"] = mean.pop("forward") + mean["backward"] + mean["optimiser step"]
    return mean


def step_flops(module: PlannerModule, optimizer, batch, autocast: bool) -> float:
    """Floating-point operations of one training step (forward and backward)."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        train_step(module, optimizer, batch, autocast)
    return counter.get_total_flops()


def step_syncs(module: PlannerModule, optimizer, batch, autocast: bool) -> list[str]:
    """Where one training step synchronises the host with the GPU (torch.cuda sync debug mode)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            train_step(module, optimizer, batch, autocast)
            torch.cuda.synchronize()
        finally:
            torch.cuda.set_sync_debug_mode("default")
    return [f"{w.filename.rsplit('/src/', 1)[-1]}:{w.lineno}" for w in caught if "synchroniz" in str(w.message)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--variants", nargs="+", default=["vanilla", "dfd_recommended"])
    parser.add_argument("--no-cache", action="store_true", help="encode every step's images with the VAE")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--views", type=int, default=6)
    parser.add_argument("--height", type=int, default=64)
    parser.add_argument("--width", type=int, default=112)
    parser.add_argument("--data", default="", help="a stored world: its first train samples form the batch")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides, every variant")
    parser.add_argument("--breakdown-steps", type=int, default=3)
    parser.add_argument("--profile", action="store_true", help="torch.profiler table of the last variant")
    parser.add_argument("--flops", action="store_true", help="count the floating-point operations of a step")
    parser.add_argument("--sync-debug", action="store_true", help="list the host-device syncs of a step (GPU)")
    parser.add_argument("--channels-last", action="store_true", help="the backbone in channels_last memory format")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--bf16", action="store_true", help="bf16 autocast (as the Trainer on a GPU)")
    args = parser.parse_args()
    device = torch.device(args.device)
    sync = synchronizer(device)
    overrides = [*([] if args.no_cache else CACHED), *args.set]
    runs = {}
    for name in args.variants:
        variant, _, starts = name.partition("@")
        if starts not in ("", "computed"):
            parser.error(f"variant {name!r}: the only suffix is @computed, got @{starts}")
        module = build_module(variant, overrides, device)
        if args.channels_last:
            module.planner.encoder.backbone.to(memory_format=torch.channels_last)
        batch = make_batch(args.batch, args.data, args.views, args.height, args.width, module.config.data)
        fill_counterfactuals(module, batch)
        if not starts:
            fill_warped_starts(module, batch)
        fill_trunk(module, batch)
        optimizer = adamw(module.parameters(), module.config.train.lr, module.config.train.weight_decay,
                          fused=not args.bf16)  # as training: fused at full precision only
        runs[name] = (module, optimizer, batch.to(device), [])
    interleaved_steps(list(runs.values()), args.warmup, args.steps, args.bf16, sync)
    print(machine(device))
    print(f"batch {args.batch}, {'stored samples of ' + args.data if args.data else 'fake samples'}, latents "
          f"{'encoded every step' if args.no_cache else 'cached'}, {'bf16 autocast' if args.bf16 else 'fp32'}"
          f"{', channels_last' if args.channels_last else ''}, overrides {args.set or 'none'}")
    if args.breakdown_steps > 0:
        peaks, parts = {}, {}
        for name, (module, optimizer, batch, _) in runs.items():
            if device.type == "cuda":
                torch.cuda.reset_peak_memory_stats(device)
            parts[name] = breakdown(module, optimizer, batch, args.breakdown_steps, args.bf16, sync)
            if device.type == "cuda":
                peaks[name] = torch.cuda.max_memory_allocated(device) / 2**30
        print(f"breakdown, ms per step (mean of {args.breakdown_steps} instrumented steps):")
        print(f"  {'stage':<22}" + "".join(f"{name:>14}" for name in args.variants))
        for stage in (*STAGES, "total"):
            cells = [parts[name].get(stage) for name in args.variants]
            print(f"  {stage:<22}" + "".join(f"{'-' if c is None else f'{c * 1000:.1f}':>14}" for c in cells))
        if peaks:
            print(f"  {'peak GPU memory, GiB':<22}" + "".join(f"{peaks[name]:>14.2f}" for name in args.variants))
    if args.flops:
        flops = {name: step_flops(*runs[name][:3], args.bf16) for name in args.variants}
        print("GFLOP per training step: " + ", ".join(f"{name} {value / 1e9:.1f}" for name, value in flops.items())
              + "".join(f"; FLOP ratio {name} / {args.variants[0]}: {flops[name] / flops[args.variants[0]]:.2f}"
                        for name in args.variants[1:]))
    if args.sync_debug and device.type == "cuda":
        for name in args.variants:
            try:
                syncs = Counter(step_syncs(*runs[name][:3], args.bf16))
            except Exception as error:  # a debugging aid must not cost the timings printed below
                print(f"host-device syncs of {name}: not counted ({error!r})")
                continue
            places = ", ".join(f"{place} x{count}" for place, count in syncs.items())
            print(f"host-device syncs in one {name} step: {sum(syncs.values())}" + (f" at {places}" if syncs else ""))
    if args.profile:
        module, optimizer, batch, _ = runs[args.variants[-1]]
        activities = [torch.profiler.ProfilerActivity.CPU]
        activities += [torch.profiler.ProfilerActivity.CUDA] if device.type == "cuda" else []
        with torch.profiler.profile(activities=activities) as profiler:
            for _ in range(2):
                train_step(module, optimizer, batch, args.bf16)
            sync()
        key = "self_cuda_time_total" if device.type == "cuda" else "self_cpu_time_total"
        print(f"profile of {args.variants[-1]}, 2 steps:")
        print(profiler.key_averages().table(sort_by=key, row_limit=15))
    medians = {name: statistics.median(times) for name, (_, _, _, times) in runs.items()}
    for name, median in medians.items():
        print(f"{name}: median {median * 1000:.0f} ms per step over {args.steps} steps, "
              f"{args.batch / median:.1f} training samples/s")
    first, *others = args.variants
    for name in others:
        print(f"ratio {name} / {first}: {medians[name] / medians[first]:.2f}")


if __name__ == "__main__":
    main()
