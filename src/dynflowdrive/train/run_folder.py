"""A training run's folder: who may write it, whether it finished, and what data its planner needs.

``OUT/run.json`` records the run's status: ``running`` while a process trains it, then ``complete``,
``interrupted`` (Ctrl-C) or ``failed``; a run killed outright stays ``running`` with its lock released. It
also records the files the run wrote (``files``, relative path -> kind, of ``dynflowdrive.io.kinds.RUN_LAYOUT``).
A new ``train --out OUT`` refuses a folder that holds a run (finished or not) unless it is ``--resume``d or
``--overwrite`` starts it anew, and refuses a non-empty folder that holds no run unless ``--overwrite``;
``--overwrite`` removes exactly the files the run record lists (a record written before it listed them: the
files of the layout), never a folder and nothing else in ``checkpoints/``, ``csv/`` or ``tensorboard/``, and
only from a folder that holds a run; in someone else's folder it deletes nothing. A file of another kind
where the run writes one is refused, ``--overwrite`` or not. One process trains a folder at a time
(:func:`dynflowdrive.io.outputs.output_lock`); under DDP only the global rank 0 takes the lock and writes the
record, the other ranks train beside it.

:func:`input_spec` is what a checkpoint's planner reads (cameras, image size, previous frame, LiDAR,
horizon): training records it in the sidecar and evaluation refuses data that does not match it.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from dynflowdrive.errors import CheckpointError, MissingInputError, OutputError, UserError
from dynflowdrive.io.files import atomic_write_text
from dynflowdrive.io.kinds import RUN_CONFIG_HEADER, RUN_LAYOUT, RUN_RECORD, records, run_files
from dynflowdrive.io.outputs import check_folder_output, clean_stale_staging, json_format, output_lock, remove_files

RUN_FILE = RUN_RECORD
RUN_FORMAT = "dynflowdrive-run-v1"
CONFIG_FILE = "config.yaml"  # the fully resolved config: `train --config OUT/config.yaml` reproduces the run
RANK_VARIABLES = ("RANK", "LOCAL_RANK", "NODE_RANK", "GROUP_RANK", "SLURM_PROCID", "JSM_NAMESPACE_RANK")


def is_global_rank_zero() -> bool:
    """Whether this process is the first of its launch (torchrun, SLURM, Lightning's own launcher) or alone."""
    return all(os.environ.get(name, "0") in ("", "0") for name in RANK_VARIABLES)


def read_run(out: Path) -> dict | None:
    """The run record of ``out``, or None when there is none (or it is not this package's)."""
    path = Path(out) / RUN_FILE
    return json.loads(path.read_text()) if json_format(path) == RUN_FORMAT else None


def is_run_folder(out: Path) -> bool:
    """Whether ``out`` holds a run of this package: its record, a checkpoint sidecar or a resume state."""
    from dynflowdrive.train.checkpoint import FORMAT
    from dynflowdrive.train.resume import RESUME_FILE

    out = Path(out)
    if read_run(out) is not None or (out / "checkpoints" / RESUME_FILE).is_file():
        return True
    return json_format(out / "checkpoints" / "last.json") == FORMAT


def _describe(out: Path) -> tuple[bool, str]:
    """(finished, a phrase) for the run in ``out``."""
    record = read_run(out) or {}
    status = record.get("status")
    try:
        step = json.loads((out / "checkpoints" / "last.json").read_text()).get("step")
    except (OSError, ValueError, AttributeError):
        step = None
    at = f" (last checkpoint at step {step})" if step is not None else ""
    if status == "complete" or (status is None and step is not None):
        return True, f"a finished run{at}"
    return False, f"an unfinished run{at}, {status or 'interrupted'}"


def check_run_output(out: Path, resume: bool, overwrite: bool) -> None:
    """Refuse to start a run in ``out`` where another run or someone else's files are (see the module docstring).

    Raises:
        OutputError: one line naming ``out``, what it holds and the options that would proceed.
    """
    from dynflowdrive.train.resume import RESUME_FILE

    out = Path(out)
    if resume and overwrite:
        raise UserError("--resume continues the run in --out and --overwrite starts it anew: give one of them")
    state = check_folder_output(out, is_run_folder, overwrite or resume, "a training run", writes=RUN_LAYOUT)
    if resume and not (out / "checkpoints" / RESUME_FILE).is_file():
        raise MissingInputError(f"{out}: nothing to resume, {out / 'checkpoints' / RESUME_FILE} does not exist "
                                "(train without --resume to start the run)")
    if state == "own" and not (resume or overwrite):
        finished, what = _describe(out)
        advice = "continue it with --resume (after raising train.max_steps or train.max_epochs)" if finished else \
            "continue it with --resume"
        raise OutputError(f"{out}: holds {what}; {advice}, start it anew with --overwrite, or choose another --out")


def write_run(out: Path, status: str, files: dict[str, str] | None = None, **fields: Any) -> None:
    """Write ``out/run.json`` with ``status`` (and the fields of the record so far, less the ``error`` of an
    earlier failure once the run runs again).

    Args:
        out: the run folder.
        status: running, complete, interrupted or failed.
        files: files the run wrote (relative path -> kind), added to those the record lists; the record keeps
            those that are there.
        **fields: more entries of the record.
    """
    out = Path(out)
    record = {**(read_run(out) or {}), "format": RUN_FORMAT, "status": status, **fields,
              "updated": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    listed = {**(record.get("files") or {}), **(files or {}), RUN_FILE: RUN_LAYOUT[RUN_FILE]}
    record["files"] = {rel: kind for rel, kind in sorted(listed.items()) if rel == RUN_FILE or (out / rel).is_file()}
    if status != "failed":
        record.pop("error", None)
    atomic_write_text(out / RUN_FILE, json.dumps(record, indent=1) + "\n")


def write_resolved_config(out: Path, config: Any, data: str | Path | None = None) -> Path:
    """Write ``out/config.yaml``, every field of the run's resolved config: training from that file alone
    (``dynflowdrive train --config OUT/config.yaml --data DATA --out NEW``) reproduces the run."""
    import yaml

    from dynflowdrive.config import config_to_dict

    where = f" --data {data}" if data is not None else ""
    header = (f"{RUN_CONFIG_HEADER} `dynflowdrive train --config {CONFIG_FILE}{where} --out NEW` "
              "trains it again.\n")
    path = Path(out) / CONFIG_FILE
    atomic_write_text(path, header + yaml.safe_dump(config_to_dict(config), sort_keys=False))
    return path


@contextmanager
def claimed_run(out: str | Path, resume: bool, overwrite: bool) -> Iterator[Callable[[], None]]:
    """Hold ``out`` for one training process and keep its run record; a no-op on ranks other than 0.

    Yields a function to call once the run really starts (after a resume state was read and checked): the
    record says ``running`` from then on, and ``complete``, ``interrupted`` or ``failed`` at the end. A
    mistake found before that (a resume with another config) leaves the record as it was.

    Raises:
        OutputError: ``out`` holds something that may not be replaced, or another process trains it.
    """
    out = Path(out)
    if not is_global_rank_zero():
        yield lambda: None
        return
    started = []
    ours = is_run_folder(out)  # --overwrite removes a run's own files, never those of a folder of someone else's
    # TensorBoard names its event files by time and process: those in a folder of someone else's are not the run's
    foreign = set() if ours else set(run_files(out)) - set(RUN_LAYOUT)

    def written() -> dict[str, str]:
        return {rel: kind for rel, kind in run_files(out).items() if rel not in foreign}

    def start() -> None:
        if overwrite and not resume and ours:
            remove_files(out, records(out).get(RUN_FILE) or run_files(out))
        out.mkdir(parents=True, exist_ok=True)
        write_run(out, "running", written(), pid=os.getpid(), resumed=resume)
        started.append(True)

    with output_lock(out):
        clean_stale_staging(out)
        check_run_output(out, resume, overwrite)
        try:
            yield start
        except KeyboardInterrupt:
            if started:
                write_run(out, "interrupted", written())
            raise
        except BaseException as error:
            if started:
                write_run(out, "failed", written(), error=" ".join(str(error).split())[:500])
            raise
        if started:
            write_run(out, "complete", written())


def input_spec(sample: Any) -> dict:
    """What a planner trained on ``sample``'s source reads: cameras, image size, previous frame, LiDAR, horizon."""
    views, _, height, width = sample.images.shape
    lidar = None if sample.lidar_bev is None else list(sample.lidar_bev.shape)
    return {"cameras": int(views), "image_size": [int(height), int(width)], "history": sample.prev_images is not None,
            "lidar_bev": lidar, "horizon": int(sample.gt_trajectory.shape[0])}


def check_inputs(recorded: dict | None, sample: Any, checkpoint: Path, data: str) -> None:
    """Refuse data whose samples are not what the checkpoint's planner was trained on.

    Args:
        recorded: the sidecar's ``inputs`` (None for checkpoints written before they were recorded: not checked).
        sample: a sample of the data to be read.
        checkpoint: the checkpoint, for the message.
        data: the data and split, for the message.
    Raises:
        UserError: one line naming both and every input that differs.
    """
    if not recorded:
        return
    found = input_spec(sample)
    names = {"cameras": "cameras", "image_size": "image size (H, W)", "history": "previous frame",
             "lidar_bev": "LiDAR BEV", "horizon": "waypoints"}
    diffs = [f"{names[k]} {recorded[k]} vs {found[k]}" for k in names if k in recorded and recorded[k] != found[k]]
    if diffs:
        raise UserError(f"{checkpoint}: was trained on other inputs than {data} gives ({'; '.join(diffs)}, "
                        "checkpoint vs data): evaluate it on data of its training setting")


def check_run_config(out: Path) -> None:
    """Refuse a run's ``OUT/config.yaml`` that the package did not write for the run, before a command continues the
    run under it: its SHA-256 must be the one its last checkpoint's sidecar binds (``files.config``) or the one the
    run record ``OUT/run.json`` holds of the file's last write (``config_sha256``; a resume with section.key words
    writes the file anew before its next checkpoint). A run with neither record is not checked.

    Raises:
        CheckpointError: one line naming the file and the sidecar (or the run record) that records another one.
    """
    from dynflowdrive.io.files import sha256
    from dynflowdrive.train.bound_files import ROLES
    from dynflowdrive.train.checkpoint import checkpoint_record

    out = Path(out)
    path, sidecar = out / CONFIG_FILE, out / "checkpoints" / "last.json"
    bound = (checkpoint_record(sidecar).get("files") or {}).get("config") if sidecar.is_file() else None
    recorded = {name: digest for name, digest in ((sidecar, (bound or {}).get("sha256")),
                                                  (out / RUN_FILE, (read_run(out) or {}).get("config_sha256")))
                if digest}
    if not recorded or not path.is_file():
        return
    found = sha256(path)
    if found not in recorded.values():
        name, digest = next(iter(recorded.items()))
        raise CheckpointError(f"{path}: is not the {ROLES['config']} that {name} records (SHA-256 {found[:12]}, "
                              f"recorded {digest[:12]}): it was edited after the run wrote it; continue the run "
                              "with the config it was made with, a changed value as a section.key word "
                              "(train.max_steps=N) or another file with --config")
