"""What kind of file the package wrote at a path: the one table of kinds, and :func:`file_kind`.

Every file the package writes records its kind, in one of two ways:

- in the file itself: a JSON document's ``kind`` or ``format`` field, a safetensors header's ``kind`` or
  ``format`` entry (:data:`FORMATS` maps each format to one kind), the ``dynflowdrive_format`` member of an
  ``.npz``, the ``Software`` chunk of a PNG or the comment of a GIF that names dynflowdrive, the header line
  of a run's resolved ``config.yaml``;
- in the record of the folder that holds it, for a file that cannot carry a field (a scene's arrays, a
  table in Markdown, a VAE that diffusers writes): a dataset manifest's ``files``, a nuScenes export
  record's ``files``, a run record's ``files`` (``run.json``), or an output folder's :data:`MARKER`.

A file with neither is no file of the package's: its kind is None. An output may replace a file only of
the kind it writes itself (``dynflowdrive.io.outputs``).
"""

from __future__ import annotations

import json
import os
import zipfile
from fnmatch import fnmatch
from pathlib import Path

# kind -> what it is, for messages
KINDS: dict[str, str] = {
    "dataset_manifest": "a synthetic dataset's manifest",
    "dataset_file": "a file of a synthetic dataset",
    "cache_manifest": "a nuScenes cache's manifest",
    "cache_file": "a file of a nuScenes cache",
    "export_record": "a nuScenes export's record",
    "export_file": "a file of a nuScenes export",
    "checkpoint_weights": "checkpoint weights",
    "checkpoint_sidecar": "a checkpoint sidecar",
    "world_weights": "world-model weights",
    "resume_state": "a resume state",
    "run_record": "a run record",
    "run_config": "a run's resolved config",
    "training_log": "a training log",
    "run_metrics": "a suite run's record",
    "metrics": "a metrics JSON",
    "predictions": "saved predictions",
    "anchors": "anchor trajectories",
    "vae": "a pretrained VAE",
    "ego_mlp": "an ego-status MLP",
    "feature_cache": "a feature cache",
    "pdm_labels": "the PDM labels of a planner's modes",
    "world_health": "world-health figures",
    "episodes": "closed-loop episodes",
    "table": "a table",
    "figure": "a figure",
    "report": "a report",
    "marker": "an output folder's marker",
}

# (container, format) -> kind: the format strings the package's files carry; each names one kind
FORMATS: dict[tuple[str, str], str] = {
    ("json", "dynflowdrive-synthetic"): "dataset_manifest",
    ("json", "dynflowdrive-nuscenes-cache"): "cache_manifest",
    ("json", "dynflowdrive-nuscenes-export"): "export_record",
    ("json", "dynflowdrive-checkpoint-v1"): "checkpoint_sidecar",
    ("safetensors", "dynflowdrive-checkpoint-v1"): "checkpoint_weights",
    ("safetensors", "dynflowdrive-world-v1"): "world_weights",
    ("safetensors", "dynflowdrive-resume-v1"): "resume_state",
    ("json", "dynflowdrive-run-v1"): "run_record",
    ("json", "dynflowdrive-metrics-v1"): "metrics",
    ("npz", "dynflowdrive-predictions-v1"): "predictions",
    ("json", "dynflowdrive-anchors-v1"): "anchors",  # the metadata of .npy anchors, and inside .safetensors ones
    ("safetensors", "dynflowdrive-ego-mlp-v1"): "ego_mlp",
    ("safetensors", "dynflowdrive-pdm-labels"): "pdm_labels",
    ("json", "dynflowdrive world-health v1"): "world_health",
    ("json", "dynflowdrive world-health table v1"): "table",
    ("json", "dynflowdrive-drive-v1"): "episodes",
    ("json", "dynflowdrive-output-v1"): "marker",
}

MARKER = ".dynflowdrive.json"  # an output folder's record (dynflowdrive.io.outputs.claim_folder)
RUN_RECORD = "run.json"
MANIFEST = "manifest.json"  # a synthetic dataset's or a nuScenes cache's
EXPORT_RECORD = "dynflowdrive_export.json"
SUITE_RECORD = "metrics.json"  # a suite's record of one of its runs, in the run's folder
RUN_CONFIG_HEADER = "# The resolved config of this run."
# the files a training run writes (relative path or pattern -> kind); run.json records those it wrote
RUN_LAYOUT: dict[str, str] = {
    RUN_RECORD: "run_record",
    "config.yaml": "run_config",
    **{f"checkpoints/{name}.safetensors": "checkpoint_weights" for name in ("last", "best")},
    **{f"checkpoints/{name}.json": "checkpoint_sidecar" for name in ("last", "best")},
    **{f"checkpoints/{name}.world.safetensors": "world_weights" for name in ("last", "best")},
    "checkpoints/resume.safetensors": "resume_state",
    "pdm_labels/train.safetensors": "pdm_labels",  # model.pdm_head's labels (train/pdm_stage.py)
    "csv/metrics.csv": "training_log",
    "csv/hparams.yaml": "training_log",
    "tensorboard/hparams.yaml": "training_log",
}
RUN_EVENTS = "tensorboard/events.out.tfevents.*"  # TensorBoard's event files, one name per process
EXPORT_FOLDERS = ("samples", "sweeps", "maps", "can_bus")  # an export's folders beside its tables' VERSION/
DEPTH = 4  # how many folders up a record may list a file (a dataset's split/scene/file is 3)


def describe(kinds: str | tuple[str, ...]) -> str:
    """'checkpoint weights' or 'a table or a figure', for a message."""
    kinds = (kinds,) if isinstance(kinds, str) else kinds
    return " or ".join(KINDS[kind] for kind in kinds)


def file_kind(path: str | Path) -> str | None:
    """The kind (a key of :data:`KINDS`) the package recorded for the file at ``path``; None for a file
    that is not the package's (or no file)."""
    path = Path(os.path.abspath(path))
    if not path.is_file():
        return None
    return header_kind(path) or recorded_kind(path)


def _json(path: Path) -> dict | None:
    try:
        document = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return document if isinstance(document, dict) else None


def _of(container: str, fields: dict) -> str | None:
    """The kind that a document's or a header's ``kind`` (beside a ``format``) or ``format`` names, or None."""
    kind, found = fields.get("kind"), fields.get("format")
    if not isinstance(found, str):  # an ego-status MLP's metadata names only its kind
        return "ego_mlp" if container == "json" and kind == "ego_mlp" and "sha256" in fields else None
    if isinstance(kind, str) and kind in KINDS:
        return kind
    return FORMATS.get((container, found))


def safetensors_metadata(path: Path) -> dict:
    """The ``__metadata__`` of a safetensors header ({} when the file is no safetensors file)."""
    try:
        with open(path, "rb") as handle:
            size = int.from_bytes(handle.read(8), "little")
            if size > 100_000_000:
                return {}
            header = json.loads(handle.read(size))
    except (OSError, ValueError, UnicodeDecodeError):
        return {}
    metadata = header.get("__metadata__") if isinstance(header, dict) else None
    return metadata if isinstance(metadata, dict) else {}


def header_kind(path: Path) -> str | None:
    """The kind a file records in itself (see the module docstring), or None."""
    suffix = path.suffix.lower()
    if suffix == ".json":
        return _of("json", _json(path) or {})
    if suffix == ".safetensors":
        metadata = safetensors_metadata(path)
        try:  # anchors keep their metadata as JSON under one entry
            inner = json.loads(metadata.get("dynflowdrive", "null"))
        except (TypeError, ValueError):
            inner = None
        if isinstance(inner, dict) and _of("json", inner) == "anchors":
            return "anchors"
        if metadata.get("format") == "1" and ({"split", "alternatives"} & set(metadata)):
            return "feature_cache"  # latent and trunk caches, before they recorded their kind
        return _of("safetensors", metadata)
    if suffix == ".npy":  # anchors: their metadata beside them
        return "anchors" if _of("json", _json(path.with_suffix(".json")) or {}) == "anchors" else None
    if suffix == ".npz":
        try:
            with zipfile.ZipFile(path) as archive:
                if "dynflowdrive_format.npy" in archive.namelist():
                    return "predictions"
        except (OSError, zipfile.BadZipFile):
            pass
        return None
    if suffix in (".png", ".gif"):
        return "figure" if _image_note(path).startswith("dynflowdrive") else None
    if suffix == ".yaml" and path.name == "config.yaml":
        try:
            with open(path, encoding="utf-8") as handle:
                first = handle.readline()
        except (OSError, UnicodeDecodeError):
            return None
        return "run_config" if first.startswith(RUN_CONFIG_HEADER) else None
    return None


def _image_note(path: Path) -> str:
    """A PNG's ``Software`` text or a GIF's comment ("" when there is none)."""
    from PIL import Image

    try:
        with Image.open(path) as image:
            note = image.info.get("Software") or image.info.get("comment") or ""
    except OSError:
        return ""
    return note.decode(errors="replace") if isinstance(note, bytes) else str(note)


def recorded_kind(path: Path) -> str | None:
    """The kind that the record of a folder above ``path`` (up to :data:`DEPTH` levels) lists for it, or None."""
    for folder in list(path.parents)[:DEPTH]:
        rel = path.relative_to(folder).as_posix()
        for files in records(folder).values():
            if rel in files:
                return files[rel]
    return None


def records(folder: str | Path) -> dict[str, dict[str, str]]:
    """The records in ``folder`` and what each lists: record file name -> {relative path: kind}, the record
    itself included. Records that list no files (written before they did) give the files of their layout, and a
    run folder without a marker its suite's ``metrics.json``."""
    folder = Path(folder)
    found: dict[str, dict[str, str]] = {}
    marker = _json(folder / MARKER)
    if marker is not None and _of("json", marker) == "marker":
        found[MARKER] = {**_listed(marker), MARKER: "marker"}
    run = _json(folder / RUN_RECORD)
    if run is not None and _of("json", run) == "run_record":
        found[RUN_RECORD] = {**(_listed(run) if "files" in run else run_files(folder)), RUN_RECORD: "run_record"}
        suite = _json(folder / SUITE_RECORD)
        if MARKER not in found and suite is not None and {"variant", "seed"} <= set(suite):
            found[SUITE_RECORD] = {SUITE_RECORD: "run_metrics"}  # a suite's record of the run, before markers
    manifest = _json(folder / MANIFEST)
    kind = _of("json", manifest) if manifest is not None else None
    if kind in ("dataset_manifest", "cache_manifest"):
        member = "dataset_file" if kind == "dataset_manifest" else "cache_file"
        listed = manifest.get("files") if isinstance(manifest.get("files"), dict) else {}
        found[MANIFEST] = {**{rel: member for rel in listed}, MANIFEST: kind}
    export = _json(folder / EXPORT_RECORD)
    if export is not None and _of("json", export) == "export_record":
        listed = export.get("files")
        files = {rel: "export_file" for rel in listed} if isinstance(listed, list) else \
            export_files(folder, str(export.get("version", "")))
        found[EXPORT_RECORD] = {**files, EXPORT_RECORD: "export_record"}
    return found


def _listed(record: dict) -> dict[str, str]:
    files = record.get("files")
    if not isinstance(files, dict):
        return {}
    return {rel: kind for rel, kind in files.items()
            if isinstance(rel, str) and kind in KINDS and not Path(rel).is_absolute() and ".." not in Path(rel).parts}


def run_files(folder: str | Path) -> dict[str, str]:
    """The files of :data:`RUN_LAYOUT` and :data:`RUN_EVENTS` that are in the run folder ``folder``."""
    folder = Path(folder)
    files = {rel: kind for rel, kind in RUN_LAYOUT.items() if (folder / rel).is_file()}
    events = folder / Path(RUN_EVENTS).parent
    if events.is_dir():
        files.update({f"{events.name}/{p.name}": "training_log" for p in sorted(events.iterdir())
                      if p.is_file() and fnmatch(f"{events.name}/{p.name}", RUN_EVENTS)})
    return files


def export_files(folder: Path, version: str) -> dict[str, str]:
    """The files of an export written before its record listed them: those under its tables' folder
    (``VERSION/``) and :data:`EXPORT_FOLDERS`."""
    files = {}
    for top in (version, *EXPORT_FOLDERS):
        if top and (folder / top).is_dir():
            files.update({p.relative_to(folder).as_posix(): "export_file"
                          for p in sorted((folder / top).rglob("*")) if p.is_file()})
    return files
