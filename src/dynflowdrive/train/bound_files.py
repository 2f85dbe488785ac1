"""The files a checkpoint was made from, bound to it by SHA-256 in its sidecar.

A run reads more than its config: the frozen VAE (``world_model.vae_path``), the k-means anchors
(``model.anchors_path``), the ego-status MLP of its prior (``model.ego_prior_mlp``), the trunk donor
(``model.trunk``) and the backbone's ImageNet weights (``model.backbone_weights``); training writes the world
weights ``NAME.world.safetensors`` and the resolved config ``RUN/config.yaml`` beside the checkpoint. The sidecar's
``files`` maps each of them (:data:`ROLES`) to ``{"path", "sha256"}``. A path is relative to the sidecar's folder
when the file lies in the run folder (the sidecar's folder or its parent: ``last.world.safetensors``,
``../config.yaml``), else absolute, resolved when the checkpoint was written: never relative to the working
directory, so a command run from another folder reads the same files. A folder (a ``save_pretrained`` VAE) is
hashed over the files ``from_pretrained`` reads (:data:`VAE_FILES`).

Readers check what they read: :func:`bound_path` gives a recorded file after checking its SHA-256 (the VAE of
``world-health`` and ``visualize``), :func:`world_weights_of` checks the ``NAME.world.safetensors`` beside a
checkpoint (whatever the checkpoint is named now) against the recorded SHA-256, :func:`check_named_files` refuses
a config whose files are not the recorded ones (a reused or resumed run). A mismatch is one line naming both files
(:class:`~dynflowdrive.errors.CheckpointError`). ``run_folder.check_run_config`` refuses a run's ``config.yaml``
that is not one the package wrote for the run (``train --resume`` continues the run under it). The planner holds its
anchors, prior MLP and trunk, so inference reads none of these files. A sidecar written before files were bound has
no ``files``: nothing is checked.
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

from dynflowdrive.config import Config
from dynflowdrive.errors import CheckpointError, MissingInputError
from dynflowdrive.io.files import sha256

# role -> what it is, for messages
ROLES = {"vae": "VAE (world_model.vae_path)", "anchors": "anchors (model.anchors_path)",
         "ego_prior_mlp": "ego-status MLP (model.ego_prior_mlp)", "trunk": "trunk donor (model.trunk)",
         "backbone_weights": "backbone weights (model.backbone_weights)", "world_weights": "world weights",
         "config": "resolved config"}
# role -> the (section, field) of the config that names it
FIELDS = {"vae": ("world_model", "vae_path"), "anchors": ("model", "anchors_path"),
          "ego_prior_mlp": ("model", "ego_prior_mlp"), "trunk": ("model", "trunk"),
          "backbone_weights": ("model", "backbone_weights")}
VAE_FILES = ("config.json", "diffusion_pytorch_model.safetensors", "diffusion_pytorch_model.bin")


def file_digest(path: Path) -> str:
    """Hex SHA-256 of a file; of a folder, over the name and SHA-256 of each of its :data:`VAE_FILES`."""
    path = Path(path)
    if not path.is_dir():
        return sha256(path)
    digest = hashlib.sha256()
    for name in VAE_FILES:
        if (path / name).is_file():
            digest.update(f"{name}\0{sha256(path / name)}\n".encode())
    return digest.hexdigest()


def named_files(config: Config) -> dict[str, Path]:
    """Role -> the file or folder ``config`` makes a run read, as the config names it (a relative path is taken
    from the working directory, as training takes it)."""
    model, world = config.model, config.world_model
    used = {"vae": world.kind != "none" and world.features != "scene", "anchors": model.anchors == "kmeans",
            "backbone_weights": model.backbone_weights != "none"}
    named = {role: getattr(getattr(config, section), name) for role, (section, name) in FIELDS.items()
             if used.get(role, True)}
    return {role: Path(path) for role, path in named.items() if path}


def bound_config(record: dict, config: Config, sidecar: Path, roles: tuple[str, ...],
                 missing_ok: bool = False) -> Config:
    """``config`` with the files of ``roles`` it names replaced by those the sidecar binds (absolute, checked by
    :func:`bound_path`): what a reader that rebuilds part of the run (the world model's VAE) reads, wherever it
    runs. A sidecar written before files were bound leaves the config as it is.

    Args:
        record: the sidecar's record.
        config: the run's config (the sidecar's).
        sidecar: the sidecar, from which relative entries are taken.
        roles: the roles (:data:`FIELDS`) the reader reads.
        missing_ok: a recorded file that does not exist any more is named as recorded, unchecked, for a reader
            that reads it only where it exists.
    Raises:
        CheckpointError: the sidecar binds files but not one of these, or another file than it recorded.
        MissingInputError: a recorded file does not exist any more (unless ``missing_ok``).
    """
    replaced: dict[str, dict[str, str]] = {}
    for role in roles:
        if role not in named_files(config) or "files" not in record:
            continue
        path = bound_path(record, role, sidecar, missing_ok)
        if path is None:
            raise CheckpointError(f"{sidecar}: records no {ROLES[role]}, which its config names "
                                  f"({named_files(config)[role]}); the sidecar was edited")
        section, name = FIELDS[role]
        replaced.setdefault(section, {})[name] = str(path)
    return dataclasses.replace(config, **{section: dataclasses.replace(getattr(config, section), **fields)
                                          for section, fields in replaced.items()})


def _recorded_path(path: Path, folder: Path) -> str:
    """``path`` as the sidecar in ``folder`` records it: relative within the run folder, else absolute."""
    resolved = path.resolve()
    for base, prefix in ((folder, ""), (folder.parent, "../")):
        if resolved.is_relative_to(base):
            return prefix + resolved.relative_to(base).as_posix()
    return str(resolved)


def bind_files(config: Config, sidecar: Path, written: dict[str, Path] | None = None) -> dict[str, dict]:
    """The sidecar's ``files``: every file of :func:`named_files` and ``written`` that exists, with its SHA-256.

    Args:
        config: the run's resolved config.
        sidecar: the sidecar that will record them.
        written: role -> a file the run wrote beside the checkpoint (``world_weights``, ``config``).
    """
    folder = Path(sidecar).resolve().parent
    files = {**named_files(config), **(written or {})}
    return {role: {"path": _recorded_path(path, folder), "sha256": file_digest(path)}
            for role, path in files.items() if path.exists()}


def _resolve(entry: dict, sidecar: Path) -> Path:
    path = Path(entry["path"])
    return path if path.is_absolute() else Path(sidecar).parent / path


def bound_path(record: dict, role: str, sidecar: Path, missing_ok: bool = False) -> Path | None:
    """The file of ``role`` that the sidecar ``record`` (read from ``sidecar``) binds, after checking its SHA-256;
    None when the sidecar records none. With ``missing_ok`` a recorded file that does not exist is returned
    unchecked.

    Raises:
        MissingInputError: the recorded file does not exist any more (unless ``missing_ok``).
        CheckpointError: it holds another file than the one the checkpoint was made from.
    """
    entry = (record.get("files") or {}).get(role)
    if entry is None:
        return None
    path = _resolve(entry, sidecar)
    if not path.exists():
        if missing_ok:
            return path
        raise MissingInputError(f"{sidecar}: its run read the {ROLES[role]} {path}, which does not exist any more")
    found = file_digest(path)
    if found != entry["sha256"]:
        raise CheckpointError(f"{path}: is not the {ROLES[role]} that {sidecar} records (SHA-256 {found[:12]}, "
                              f"recorded {entry['sha256'][:12]}): it was replaced or comes from another run")
    return path


def check_named_files(record: dict, config: Config, sidecar: Path, what: str) -> None:
    """Refuse ``config`` when a file it names (from the working directory) is not the one the sidecar binds.

    Args:
        record: the sidecar's record.
        config: the config that would rebuild or continue the run.
        sidecar: the sidecar, for the message.
        what: what would use the files, for the message (e.g. "the resumed run").
    Raises:
        CheckpointError: one line naming the config's file and the recorded one.
    """
    files = record.get("files") or {}
    for role, path in named_files(config).items():
        entry = files.get(role)
        if entry is None:
            continue
        recorded = _resolve(entry, sidecar)
        found = file_digest(path) if path.exists() else "missing"
        if found != entry["sha256"]:
            raise CheckpointError(f"{path}: is not the {ROLES[role]} of {sidecar}, which records {recorded} "
                                  f"(SHA-256 {found[:12]} vs {entry['sha256'][:12]}); {what} would read another "
                                  "file than the run was made from")


def world_weights_of(record: dict, sidecar: Path, beside: Path) -> Path | None:
    """``beside`` (the checkpoint's ``NAME.world.safetensors``) after checking it against the SHA-256 its sidecar
    records; None when there is no such file. A sidecar written before files were bound takes it unchecked.

    Raises:
        CheckpointError: the sidecar records no world weights (the file comes from another run) or other ones.
    """
    if not beside.is_file():
        return None
    if "files" not in record:
        return beside
    entry = record["files"].get("world_weights")
    if entry is None:
        raise CheckpointError(f"{beside}: lies beside {sidecar}, which records no world weights: it comes from "
                              "another run")
    found = sha256(beside)
    if found != entry["sha256"]:
        raise CheckpointError(f"{beside}: is not the world weights that {sidecar} records (SHA-256 {found[:12]}, "
                              f"recorded {entry['sha256'][:12]}): it was replaced or comes from another run")
    return beside


# where a run's data lie, how they are read and how runs are scored: not part of what a checkpoint was made from
UNBOUND_FIELDS = ("pdm", "data.path", "data.workers", "world.test_scenes", "allow_untrained")


def config_differences(stored: Config, given: Config) -> list[str]:
    """The dotted fields in which ``given`` differs from a checkpoint's ``stored`` config, sorted, leaving out
    :data:`UNBOUND_FIELDS`."""
    from dynflowdrive.config import config_to_dict

    def flat(tree: dict, prefix: str = "") -> dict:
        items: dict = {}
        for key, value in tree.items():
            name = f"{prefix}{key}"
            items.update(flat(value, f"{name}.") if isinstance(value, dict) else {name: value})
        return items

    first, second = flat(config_to_dict(stored)), flat(config_to_dict(given))
    return sorted(name for name in first.keys() | second.keys() if first.get(name) != second.get(name)
                  and not any(name == field or name.startswith(f"{field}.") for field in UNBOUND_FIELDS))
