"""The files of a checkpoint folder, read and written safely.

Reading never unpickles anything but tensors (``torch.load(weights_only=True)``), checks each
file's SHA-256 against the manifest before it is parsed, and reads no more of a manifest than a
manifest can be (a FIFO or ``/dev/zero`` dressed as one cannot hang or fill the service).
Writing goes through a temporary file and a rename, so a reader never sees half a file.
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
import tempfile
from pathlib import Path

import torch
from pydantic import ValidationError

from tbmsim.checkpoint.errors import CheckpointError, format_errors
from tbmsim.checkpoint.manifest import MANIFEST_FILE, Manifest
from tbmsim.checkpoint.summary import PLANNER_EVALUATION_FILE, PlannerEvaluation

__all__ = [
    "MAX_MANIFEST_BYTES",
    "atomic_write",
    "load_tensors",
    "read_manifest",
    "read_planner_evaluation",
    "save_tensors",
    "sha256_of",
    "write_manifest",
    "write_planner_evaluation",
]

MAX_MANIFEST_BYTES = 1 << 20


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _read_json(path: Path) -> object:
    """The JSON of a small file of a checkpoint folder, read boundedly."""
    try:
        # A FIFO would block the scan forever and /dev/zero would fill the memory: only a
        # regular file of a manifest's size is read, and no more than that is read from it.
        info = path.stat()
        if not stat.S_ISREG(info.st_mode):
            raise CheckpointError(f"{path}: not a regular file")
        if info.st_size > MAX_MANIFEST_BYTES:
            raise CheckpointError(f"{path}: {info.st_size} bytes, more than {MAX_MANIFEST_BYTES}")
        with path.open("rb") as handle:
            data = handle.read(MAX_MANIFEST_BYTES + 1)
        if len(data) > MAX_MANIFEST_BYTES:
            raise CheckpointError(f"{path}: grew past {MAX_MANIFEST_BYTES} bytes")
        text = data.decode("utf-8")
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise CheckpointError(f"{path}: cannot read: {err}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise CheckpointError(f"{path}: not valid JSON: {err}") from None


def read_manifest(path: str | Path) -> Manifest:
    """Read and validate ``manifest.json`` of a checkpoint folder (or the file itself)."""
    path = Path(path)
    manifest_path = path / MANIFEST_FILE if path.is_dir() else path
    raw = _read_json(manifest_path)
    try:
        return Manifest.model_validate(raw)
    except ValidationError as err:
        raise CheckpointError(f"{manifest_path}: invalid manifest: {format_errors(err)}") from None


def read_planner_evaluation(folder: str | Path) -> PlannerEvaluation | None:
    """The folder's ``planner_evaluation.json``, validated (None where there is none)."""
    path = Path(folder) / PLANNER_EVALUATION_FILE
    if not path.exists() and not path.is_symlink():
        return None
    raw = _read_json(path)
    try:
        return PlannerEvaluation.model_validate(raw)
    except ValidationError as err:
        raise CheckpointError(
            f"{path}: invalid planner evaluation: {format_errors(err)}"
        ) from None


def write_planner_evaluation(folder: str | Path, evaluation: PlannerEvaluation) -> Path:
    """Write ``planner_evaluation.json`` atomically (validated again first); its path."""
    PlannerEvaluation.model_validate(evaluation.model_dump())
    path = Path(folder) / PLANNER_EVALUATION_FILE
    atomic_write(path, (evaluation.model_dump_json(indent=1) + "\n").encode("utf-8"))
    return path


def load_tensors(path: Path, sha256: str) -> dict[str, torch.Tensor]:
    """A plain tensor file whose SHA-256 is ``sha256``, read with ``weights_only``; any other
    file is a :class:`CheckpointError` naming it."""
    if not path.is_file():
        raise CheckpointError(f"{path}: no such file")
    actual = sha256_of(path)
    if actual != sha256:
        raise CheckpointError(f"{path}: sha256 {actual} does not match the manifest's {sha256}")
    try:
        tensors = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as err:  # noqa: BLE001 - any failure to read is one kind of error here
        first_line = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(
            f"{path}: not a plain tensor file (refused by torch.load weights_only): {first_line}"
        ) from None
    if not isinstance(tensors, dict) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in tensors.items()
    ):
        raise CheckpointError(f"{path}: expected a mapping of names to tensors")
    return tensors


def atomic_write(path: Path, payload: bytes) -> None:
    """Write ``payload`` to ``path`` so that a reader (the service scanning models/) sees the
    old file or the new one, never half of one."""
    fd, temp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(payload)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(temp_name, 0o644)
        os.replace(temp_name, path)
    except BaseException:
        Path(temp_name).unlink(missing_ok=True)
        raise


def save_tensors(tensors: dict[str, torch.Tensor], path: Path) -> str:
    """Write a plain tensor file atomically; its SHA-256."""
    fd, temp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    os.close(fd)
    try:
        torch.save(tensors, temp_name)
        os.chmod(temp_name, 0o644)
        os.replace(temp_name, path)
    except BaseException:
        Path(temp_name).unlink(missing_ok=True)
        raise
    return sha256_of(path)


def write_manifest(folder: str | Path, manifest: Manifest) -> None:
    """Write ``manifest.json`` atomically (validated again first)."""
    Manifest.model_validate(manifest.model_dump())
    text = manifest.model_dump_json(indent=2) + "\n"
    atomic_write(Path(folder) / MANIFEST_FILE, text.encode("utf-8"))
