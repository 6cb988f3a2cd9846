"""Adapter directories on disk <-> the registry's JSON upload and per-file downloads.

An adapter is a PEFT directory (`adapter_config.json`, `adapter_model.safetensors`, maybe more). The
upload carries every top-level file as base64; a download writes each file to a temporary name,
checks its size and SHA-256 against the registry's record, and renames it into place, so a partial
or corrupt download never looks like an adapter.
"""

from __future__ import annotations

import base64
import hashlib
import os
import re
from pathlib import Path

from expres.schemas.jobs import (
    ADAPTER_FILE_NAME_PATTERN,
    REQUIRED_ADAPTER_FILES,
    AdapterFile,
    AdapterMetadata,
    AdapterUpload,
)

_FILE_NAME = re.compile(ADAPTER_FILE_NAME_PATTERN)


def adapter_upload(directory: str | os.PathLike[str], metadata: AdapterMetadata) -> AdapterUpload:
    """The upload of every regular top-level file of `directory`; refuses a directory that lacks the
    PEFT files or holds names the registry would refuse, before anything is sent."""
    root = Path(directory)
    if not root.is_dir():
        raise FileNotFoundError(f"adapter directory {root} does not exist or is not a directory")
    files: dict[str, str] = {}
    for path in sorted(root.iterdir()):
        if not path.is_file():
            continue
        if not _FILE_NAME.match(path.name):
            raise ValueError(f"adapter file name {path.name!r} does not match {ADAPTER_FILE_NAME_PATTERN}")
        files[path.name] = base64.b64encode(path.read_bytes()).decode("ascii")
    missing = [name for name in REQUIRED_ADAPTER_FILES if name not in files]
    if missing:
        raise ValueError(f"adapter directory {root} lacks {', '.join(missing)} (a PEFT adapter needs them)")
    return AdapterUpload(metadata=metadata, files=files)


def prepare_directory(dest_dir: str | os.PathLike[str]) -> Path:
    root = Path(dest_dir)
    root.mkdir(parents=True, exist_ok=True)
    return root


def write_verified(root: Path, record: AdapterFile, content: bytes) -> Path:
    """Writes one downloaded file after checking it against the registry's size and SHA-256."""
    if not _FILE_NAME.match(record.name):
        raise ValueError(f"registry file name {record.name!r} is not a plain file name")
    digest = hashlib.sha256(content).hexdigest()
    if len(content) != record.size_bytes or digest != record.sha256:
        raise OSError(
            f"download of {record.name} is corrupt: {len(content)} bytes with sha256 {digest}, "
            f"expected {record.size_bytes} bytes with sha256 {record.sha256}"
        )
    final = root / record.name
    partial = root / f".{record.name}.partial"
    with open(partial, "wb") as handle:
        handle.write(content)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(partial, final)
    return final
