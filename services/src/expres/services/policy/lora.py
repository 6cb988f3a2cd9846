"""Several PEFT LoRA adapters on one trunk: load, activate, deactivate, delete without reloading the base.

PEFT injects its LoRA layers into the trunk in place, so the policy keeps calling the same module; with
no adapter active the layers are disabled and the trunk computes exactly the base model.
An adapter directory is PEFT's format (adapter_config.json + adapter_model.safetensors), optionally with
`expres_adapter.json` naming the base checkpoint and encoder it was trained on (a mismatch is refused),
and `encoder.safetensors` when the adapter adapts the encoder as well (the policy keeps that encoder
beside the base one; this module handles the trunk's LoRA only).
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

from torch import nn

ADAPTER_CONFIG_FILE = "adapter_config.json"
ADAPTER_WEIGHTS_FILE = "adapter_model.safetensors"
ADAPTER_METADATA_FILE = "expres_adapter.json"


class AdapterError(ValueError):
    """Unknown adapter name, unreadable adapter directory, or an adapter for another base model."""


class AdapterSet:
    def __init__(self, trunk: nn.Module, checkpoint_id: str, encoder_id: str) -> None:
        self._trunk = trunk
        self._checkpoint_id = checkpoint_id
        self._encoder_id = encoder_id
        self._peft: Any = None  # peft.PeftModel once the first adapter is loaded
        # Public name -> PEFT's name. PEFT turns adapter names into module attributes, so names like
        # "eval" or ids with dots break it; internally every adapter is "adapter_<n>".
        self._internal: dict[str, str] = {}
        self._counter = 0
        self._active: str | None = None

    @property
    def names(self) -> list[str]:
        return list(self._internal)

    @property
    def active(self) -> str | None:
        return self._active

    def load(self, name: str, directory: Path) -> None:
        if not isinstance(name, str) or not name.strip():
            raise AdapterError(f"adapter name must be a non-empty string, got {name!r}")
        if name in self._internal:
            raise AdapterError(f"adapter {name!r} is already loaded; delete it first to replace it")
        directory = Path(directory)
        check_adapter_directory(directory, self._checkpoint_id, self._encoder_id)
        from peft import PeftModel

        internal = f"adapter_{self._counter}"
        with warnings.catch_warnings():
            # PEFT checks the new adapter's file against every loaded adapter's keys and warns that the
            # others' keys are "missing"; the new adapter itself loads completely.
            warnings.filterwarnings("ignore", message="Found missing adapter keys")
            try:
                if self._peft is None:
                    self._peft = PeftModel.from_pretrained(self._trunk, str(directory), adapter_name=internal)
                else:
                    self._peft.load_adapter(str(directory), adapter_name=internal)
            except (ValueError, KeyError, RuntimeError) as exc:
                raise AdapterError(f"adapter {directory} does not fit this policy's trunk: {exc}") from exc
        self._trunk.requires_grad_(False)
        self._counter += 1
        self._internal[name] = internal
        self._apply(self._active)  # loading never changes which adapter serves

    def set(self, name: str | None) -> None:
        if name is not None and name not in self._internal:
            raise AdapterError(
                f"unknown adapter {name!r}; loaded adapters: {self.names} (or None for the base)"
            )
        self._apply(name)

    def delete(self, name: str) -> None:
        if name not in self._internal:
            raise AdapterError(f"unknown adapter {name!r}; loaded adapters: {self.names}")
        if len(self._internal) == 1:
            # PEFT keeps at least one adapter; removing the last one means removing the LoRA layers.
            self._peft.base_model.unload()
            self._peft = None
        else:
            with warnings.catch_warnings():  # PEFT announces its own choice of next adapter; we set ours
                warnings.filterwarnings("ignore", message="Adapter .* was active which is now deleted")
                self._peft.base_model.delete_adapter(self._internal[name])
        del self._internal[name]
        self._apply(None if self._active == name else self._active)

    def _apply(self, name: str | None) -> None:
        if self._peft is not None:
            lora = self._peft.base_model
            if name is None:
                lora.disable_adapter_layers()
            else:
                lora.set_adapter(self._internal[name])
                lora.enable_adapter_layers()
            self._trunk.requires_grad_(False)  # set_adapter marks the adapter trainable; serving never trains
        self._active = name


def check_adapter_directory(directory: Path, checkpoint_id: str, encoder_id: str) -> dict[str, Any]:
    """Raise AdapterError unless `directory` holds a PEFT adapter trained on this base; returns metadata."""
    for file_name in (ADAPTER_CONFIG_FILE, ADAPTER_WEIGHTS_FILE):
        if not (directory / file_name).is_file():
            raise AdapterError(f"{directory} is not a PEFT adapter directory: {file_name} is missing")
    metadata_path = directory / ADAPTER_METADATA_FILE
    if not metadata_path.is_file():
        return {}
    try:
        metadata = json.loads(metadata_path.read_text())
    except json.JSONDecodeError as exc:
        raise AdapterError(f"{metadata_path} is not valid JSON: {exc}") from exc
    for key, expected in (("base_checkpoint_id", checkpoint_id), ("encoder_id", encoder_id)):
        found = metadata.get(key)
        if found is not None and found != expected:
            raise AdapterError(
                f"adapter {directory} was trained for {key} {found!r}, this policy has {expected!r}"
            )
    return dict(metadata)
