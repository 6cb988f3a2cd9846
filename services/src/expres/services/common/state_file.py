"""Small JSON state files that survive a crash: written whole or not at all, read back or ignored.

A service's derived state (the adapter it serves, the trigger's outcome window) lives beside its data;
the write goes to a partial file that is fsynced and renamed over the old one, so a crash leaves either
the old or the new state, never half of one.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)


def write_state(path: Path, state: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.name}.partial")
    with open(partial, "w", encoding="utf-8") as handle:
        json.dump(state, handle)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(partial, path)


def read_state(path: Path) -> dict[str, Any] | None:
    """The stored object, or None when there is none; an unreadable file is logged and ignored."""
    try:
        state = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        logger.warning("ignoring unreadable state file %s: %s", path, exc)
        return None
    if not isinstance(state, dict):
        logger.warning("ignoring state file %s: expected a JSON object", path)
        return None
    return state
