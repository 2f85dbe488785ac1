"""What training does when the numbers go bad: it stops, says where, and keeps the last good checkpoint.

A loss term that is NaN or inf stops the run at that optimiser step with one line naming the terms, the
step, the epoch, the batch and its first samples (:class:`NonFiniteLossError`, raised from
``PlannerModule.training_step`` before the optimiser steps on it). Every checkpoint writer first checks
that the weights it is about to write are finite (:func:`check_finite_state`), so a good file on disk is
never replaced by a bad one.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from torch import Tensor

from dynflowdrive.errors import UserError

# The terms of PlannerModule._losses that are checked: the loss, its parts and the stability S_n that feeds
# the selection of n*.
CHECKED_TERMS = ("loss", "trajectory", "score", "rec", "flow", "stability")


class NonFiniteLossError(UserError, RuntimeError):
    """A training loss term is NaN or inf."""


class NonFiniteWeightsError(RuntimeError):
    """Weights about to be written to a checkpoint hold NaN or inf."""


def non_finite_flags(terms: Mapping[str, Tensor], names: Sequence[str] = CHECKED_TERMS) -> Tensor:
    """(len(names),) float tensor: 1 where the term is NaN or inf, else 0 (on the terms' device, no sync)."""
    return torch.stack([(~torch.isfinite(terms[name].detach())).any().float() for name in names])


def non_finite_loss_message(terms: Mapping[str, Tensor], bad: Sequence[str], step: int, epoch: int, batch: int,
                            samples: Sequence[object] = ()) -> str:
    """The one-line message of a :class:`NonFiniteLossError`.

    Args:
        terms: the step's loss terms (scalars); their local values are listed.
        bad: the names of the terms that are not finite (on any process).
        step: optimiser steps taken before this batch (the step that was refused).
        epoch: the epoch of the batch.
        batch: the batch's index within its epoch.
        samples: identifiers of the batch's samples (the first few are named).
    """
    values = ", ".join(f"{name}={float(terms[name].detach()):.4g}" for name in CHECKED_TERMS if name in terms)
    shown = ", ".join(str(s) for s in list(samples)[:4]) + (", ..." if len(samples) > 4 else "")
    where = f"epoch {epoch}, batch {batch}" + (f"; samples {shown}" if shown else "")
    return (f"training stopped: loss term(s) {', '.join(bad)} became NaN or inf at step {step} ({where}); values: "
            f"{values}. The optimiser did not step on it and no checkpoint was written from it; --resume with a "
            "train.grad_clip, or train anew with a lower train.lr")


def check_finite_state(state: Mapping[str, Tensor], target: str | Path) -> None:
    """Refuse to write ``target`` when a floating-point tensor of ``state`` holds NaN or inf.

    Raises:
        NonFiniteWeightsError: naming the first bad tensor; nothing has been written.
    """
    bad = [name for name, tensor in state.items()
           if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all())]
    if bad:
        more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
        raise NonFiniteWeightsError(f"refusing to write {target}: {bad[0]}{more} holds NaN or inf; "
                                    "the checkpoint already there is kept")
