"""The main report's first lines: whether its two planner rows are one planner, the machine, the job's duration.

The rows are compared where they can only agree by construction: the two checkpoints' planner tensors, bit for
bit. In the recommended reading (world_model.features: grid, loss_modes: gt) the world model's losses never
reach the planner's weights and n* stays the L2-closest mode, so DynFlowDrive trains vanilla's planner; the
report says so when the tensors show it, and by how much the planners differ when they do not.
"""

from __future__ import annotations

import platform
from dataclasses import dataclass
from pathlib import Path

import torch

from dynflowdrive.config import Config
from dynflowdrive.train.checkpoint import checkpoint_record, read_checkpoint


@dataclass(frozen=True)
class PlannerDifference:
    """How two planners' state dicts differ.

    Attributes:
        tensors: tensors the two share by name and shape.
        differing: shared tensors whose values are not equal bit for bit.
        largest: the largest absolute difference of a value over the shared tensors (0 when none differs).
        unshared: tensors that only one planner has, or that the two have in other shapes.
    """

    tensors: int
    differing: int
    largest: float
    unshared: int

    @property
    def identical(self) -> bool:
        """The same tensors with the same values: one planner."""
        return self.differing == 0 and self.unshared == 0 and self.tensors > 0


def compare_states(first: dict[str, torch.Tensor], second: dict[str, torch.Tensor]) -> PlannerDifference:
    """Compare two planners' state dicts tensor by tensor (names, shapes, dtypes and every bit of every value)."""
    shared = [name for name in first if name in second and first[name].shape == second[name].shape
              and first[name].dtype == second[name].dtype]
    differing = [name for name in shared if not torch.equal(first[name], second[name])]
    largest = max((float((first[name].double() - second[name].double()).abs().max()) for name in differing
                   if first[name].numel()), default=0.0)
    return PlannerDifference(len(shared), len(differing), largest, len(set(first) | set(second)) - len(shared))


def compare_checkpoints(first: str | Path, second: str | Path) -> PlannerDifference:
    """:func:`compare_states` of two checkpoints' planners (``NAME.safetensors``, checked against its sidecar)."""
    return compare_states(read_checkpoint(first)[0], read_checkpoint(second)[0])


def checkpoint_world(path: str | Path) -> dict:
    """The ``world_model`` section of the config a checkpoint was trained with ({} when its sidecar has none)."""
    return checkpoint_record(path).get("config", {}).get("world_model", {})


def processor() -> str:
    """The CPU's model name and whether it has AVX-512 (from /proc/cpuinfo; ``platform.processor()`` elsewhere).

    Training numbers depend on it: torch's kernels differ in the last bits from one CPU to another.
    """
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or platform.machine()
    names = [line.split(":", 1)[1].strip() for line in info.splitlines() if line.startswith("model name")]
    extension = "AVX-512" if " avx512f" in info else "no AVX-512"
    return f"{names[0] if names else platform.processor() or platform.machine()} ({platform.machine()}, {extension})"


def identity_lines(rows: tuple[tuple[str, str], tuple[str, str]], records: dict[str, dict],
                   difference: PlannerDifference, world: dict, nstar_changed: float | None = None) -> list[str]:
    """The report's opening paragraph: one planner or two, why, and what the second one cost.

    Args:
        rows: ((label, key) of the baseline, (label, key) of the flow row), as the report's table lists them.
        records: each run's record by key (``train_seconds``, and ``test`` with ``l2_avg``, maybe ``pdms``).
        difference: the two checkpoints' planners compared (:func:`compare_checkpoints`).
        world: the flow run's ``world_model`` section (:func:`checkpoint_world`).
        nstar_changed: the fraction of the health section's val samples where n* leaves the L2-closest mode.
    """
    (base_label, base_key), (flow_label, flow_key) = rows
    base, flow = records[base_key], records[flow_key]
    cost = (f"{flow['train_seconds'] / base['train_seconds']:.1f}x {base_label}'s training time "
            f"({flow['train_seconds']:.0f} s against {base['train_seconds']:.0f} s)"
            if base.get("train_seconds") and "train_seconds" in flow else None)
    if difference.identical:
        if (world.get("features"), world.get("loss_modes")) == ("grid", "gt"):
            reading = ("In the recommended reading (world_model.features: grid, loss_modes: gt) the world model does "
                       "not reach the planner's weights: its world latent is the frozen VAE's grid and L_rec and "
                       "L_flow are taught on the logged trajectory, so no gradient of theirs reaches the planner")
        else:
            reading = "The world model did not reach the planner's weights"
        nstar = "" if nstar_changed is None else (f" (it leaves it in {100 * nstar_changed:.1f} % of the val samples "
                                                  "of the world-model section)")
        text = (f"**{base_label} and {flow_label} are one planner here.** Their checkpoints' {difference.tensors} "
                f"planner tensors are equal bit for bit, so the two rows agree to every digit. {reading}; and n* "
                f"stays the L2-closest mode{nstar}. {flow_label} trains {base_label}'s planner"
                + (f", here in {cost}." if cost else "."))
        return [text, ""]
    if difference.unshared:
        how = f"{difference.unshared} of their tensors are in one planner only or of another shape"
    else:
        how = (f"{difference.differing} of their {difference.tensors} planner tensors differ, by at most "
               f"{difference.largest:.3g}")
    delta = f"test L2 avg {flow['test']['l2_avg'] - base['test']['l2_avg']:+.3f} m"
    if "pdms" in flow["test"] and "pdms" in base["test"]:
        delta += f", test PDMS {flow['test']['pdms'] - base['test']['pdms']:+.1f}"
    text = f"**{base_label} and {flow_label} are two planners**: {how}; {flow_label} − {base_label}: {delta}."
    return [text + (f" {flow_label} trained in {cost}." if cost else ""), ""]


def duration_line(seconds: float, reused: tuple[str, ...]) -> str:
    """The job's one duration: the wall clock of this invocation, and whether that is the job from nothing.

    Args:
        seconds: the invocation's wall time.
        reused: what it read instead of making (e.g. "the world"); empty when it made everything.
    """
    said = f"{seconds:,.0f} s ({seconds / 60:.1f} min), the wall clock of this invocation"
    if not reused:
        return f"Duration: {said}, from nothing (it read no world, VAE, latents or run of an earlier invocation)."
    listed = ", ".join(reused[:-1]) + " and " + reused[-1] if len(reused) > 1 else reused[0]
    return f"Duration: {said}, not from nothing: it read {listed} from an earlier invocation."


def machine_line() -> str:
    """The CPU, torch's threads and version: what the report's last digits depend on."""
    return f"Machine: {processor()}, {torch.get_num_threads()} torch threads, torch {torch.__version__}."


def reused_inputs(world_there: bool, flow: Config, run_folders: dict[str, Path]) -> tuple[str, ...]:
    """What an earlier invocation left that this one reads instead of making, looked at before it starts.

    Args:
        world_there: the synthetic world was generated already.
        flow: the flow run's resolved config (where its VAE and latent cache live).
        run_folders: each run's folder by its label; one with ``metrics.json`` has finished.
    """
    reused = ["the world"] if world_there else []
    world = flow.world_model
    if world.kind != "none" and world.features != "scene":
        if world.vae_path and (Path(world.vae_path) / "config.json").is_file():
            reused.append(f"the VAE ({world.vae_path})")
        if world.cache_latents and any(Path(world.latent_cache_dir).glob("latents-*")):
            reused.append(f"VAE latents ({world.latent_cache_dir})")
    reused += [f"the {label} run" for label, folder in run_folders.items() if (folder / "metrics.json").is_file()]
    return tuple(reused)
