"""The embedded Vision-Language-Action policy: frozen fused encoder, LoRA-ready trunk, binned action chunks.

Importing this package is cheap (no torch): `services.policy.cli` lives inside it and the `expres` router
imports every command module at start-up. The heavy names resolve on first access.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from services.policy.protocol import Policy

if TYPE_CHECKING:
    from services.policy.checkpoint import default_checkpoint_dir
    from services.policy.embedded import EmbeddedPolicy, load_policy

__all__ = ["EmbeddedPolicy", "Policy", "default_checkpoint_dir", "load_policy"]

_LAZY = {
    "load_policy": "services.policy.embedded",
    "EmbeddedPolicy": "services.policy.embedded",
    "default_checkpoint_dir": "services.policy.checkpoint",
}


def __getattr__(name: str) -> Any:
    module_name = _LAZY.get(name)
    if module_name is None:
        raise AttributeError(f"module 'services.policy' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(module_name), name)
