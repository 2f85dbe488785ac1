"""The training log after Ctrl-C and the command an interrupt prints (train/resume.py, train/loop.py).

A tiny vanilla planner on the tiny world of tests/test_reliability.py: 14 train samples in batches of 4 make 4
steps an epoch; 6 steps with a resume state every 2 write states at step 2 (mid-epoch), 4 (the epoch's end,
after its validation) and 6. Ctrl-C is a real SIGINT sent to this process from a callback, right after each step
(and once during the epoch's validation); the run is then continued with exactly the command the interrupt
printed, words split as a shell splits them, and ``csv/metrics.csv`` must equal the uninterrupted run's byte
for byte. The CSV holds the epoch, the step and the logged losses; there is no wall-clock column, so the
whole file is compared.

What it guards: a state written at a step's end and Ctrl-C right after it would lose that step's row (Lightning
logs it after the batch-end hooks), and a resume from an epoch-end state would log every later row under
step + 1 (Lightning's restart counts one step too many when ``train.max_steps`` is set).
"""

from __future__ import annotations

import os
import shlex
import signal
from functools import partial
from pathlib import Path

import lightning as L
import pytest
from safetensors.torch import load_file

import dynflowdrive.train.loop as loop
from dynflowdrive.cli import main
from dynflowdrive.data.synthetic.generate import generate_dataset
from tests.test_reliability import TINY, WORLD

pytestmark = [pytest.mark.filterwarnings("ignore:.*does not have many workers:UserWarning"),
              pytest.mark.usefixtures("one_thread")]

RUN = [*TINY, "train.batch_size=4", "train.max_steps=6", "train.max_epochs=5", "train.warmup_steps=1",
       "train.resume_every=2"]


@pytest.fixture(autouse=True)
def interrupts_raise():
    """Ctrl-C raises KeyboardInterrupt here, whatever an earlier test of this process left as the SIGINT handler
    (one run of the suite found it ignored when these tests ran); the handler before is put back after."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("resume_log") / "world"
    generate_dataset(root, WORLD, seed=0, progress=False)
    return root


@pytest.fixture(scope="module")
def reference(world, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("resume_log") / "reference"
    assert main(["train", "--data", str(world), "--out", str(out), "--quiet", *RUN]) == 0
    return out


class CtrlC(L.Callback):
    """SIGINT to this process, as a terminal's Ctrl-C, in ``hook`` at global step ``step``."""

    def __init__(self, hook: str, step: int) -> None:
        self.hook, self.step = hook, step

    def on_train_batch_end(self, trainer: L.Trainer, *args) -> None:
        self._maybe(trainer, "on_train_batch_end")

    def on_validation_batch_start(self, trainer: L.Trainer, *args) -> None:
        self._maybe(trainer, "on_validation_batch_start")

    def _maybe(self, trainer: L.Trainer, hook: str) -> None:
        if hook == self.hook and trainer.global_step == self.step and not trainer.sanity_checking:
            os.kill(os.getpid(), signal.SIGINT)


def printed_command(err: str) -> list[str]:
    """The words of the command between backticks in the interrupt's last line."""
    line = err.strip().splitlines()[-1]
    assert line.startswith("interrupted at step ") and line.count("`") == 2, line
    words = shlex.split(line.split("`")[1])
    assert words[:2] == ["dynflowdrive", "train"], words
    return words[1:]


CASES = [("on_train_batch_end", step) for step in range(1, 7)] + [("on_validation_batch_start", 4)]


@pytest.mark.parametrize(("hook", "step"), CASES, ids=[f"{hook}-{step}" for hook, step in CASES])
def test_ctrl_c_then_the_printed_command_gives_the_uninterrupted_csv(world, reference, tmp_path, monkeypatch,
                                                                     capsys, hook, step):
    out = tmp_path / "run dir"  # a space: the printed command quotes it
    monkeypatch.setattr(loop, "train", partial(loop.train, callbacks=[CtrlC(hook, step)]))
    assert main(["train", "--data", str(world), "--out", str(out), "--quiet", *RUN]) == 130
    monkeypatch.undo()
    command = printed_command(capsys.readouterr().err)
    assert ("--resume" in command) == (step > 2)  # the first state is written after step 2's row is logged
    assert main(command) == 0, capsys.readouterr().err[-2000:]
    assert (out / "csv" / "metrics.csv").read_bytes() == (reference / "csv" / "metrics.csv").read_bytes()
    ours, theirs = (load_file(str(run / "checkpoints" / "last.safetensors")) for run in (out, reference))
    assert ours.keys() == theirs.keys() and all(ours[k].equal(theirs[k]) for k in ours)


def test_the_uninterrupted_csv_has_a_row_per_step_and_one_validation_row(reference):
    rows = (reference / "csv" / "metrics.csv").read_text().splitlines()
    assert rows[0].split(",")[:3] == ["epoch", "step", "train/loss"]
    steps = [row.split(",")[:2] for row in rows[1:]]
    # steps 0..5 and epoch 0's validation row, logged under its last step
    assert steps == [["0", "0"], ["0", "1"], ["0", "2"], ["0", "3"], ["0", "3"], ["1", "4"], ["1", "5"]]
