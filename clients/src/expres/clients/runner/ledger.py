"""The run's ledger: one JSON line per unit of work, so an interrupted run resumes where it stopped.

A unit is named by a key (e.g. `s0/eval/full/in_distribution/stack_bowls/3`). `start` records that a
unit with side effects began (and the episode or job id it uses), so a resumed run can clean up what
a half-done unit left behind; `done` records its result. Each line is flushed and fsynced before the
unit counts as done; a torn last line (crash mid-write) is ignored.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any


class ExperimentError(RuntimeError):
    """A run cannot go on (a service answered what the protocol cannot use); rerun to resume."""


def json_number(value: Any) -> float | None:
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else None


def json_scalars(data: dict[str, Any]) -> dict[str, Any]:
    """The JSON scalars of a metrics dict (per-batch loss lists are left to the service's own record)."""
    return {k: v for k, v in data.items() if isinstance(v, str | int | float | bool) or v is None}


class Ledger:
    def __init__(self, path: Path) -> None:
        self.path = path
        self.done: dict[str, dict[str, Any]] = {}
        self.started: dict[str, dict[str, Any]] = {}
        self._order: list[str] = []
        if path.exists():
            self._load()
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file = path.open("a", encoding="utf-8")
        if path.stat().st_size and not path.read_bytes().endswith(b"\n"):
            self._file.write("\n")  # end the torn line so the next entry starts on its own

    def _load(self) -> None:
        with self.path.open(encoding="utf-8") as handle:
            for line in handle:
                try:
                    entry = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a torn line from a crash mid-write
                key, state = entry.get("key"), entry.get("state")
                if not isinstance(key, str):
                    continue
                if state == "done":
                    if key not in self.done:
                        self._order.append(key)
                    self.done[key] = entry.get("data", {})
                    self.started.pop(key, None)
                elif state == "start":
                    self.started[key] = entry.get("data", {})

    def __contains__(self, key: str) -> bool:
        return key in self.done

    def get(self, key: str) -> dict[str, Any] | None:
        return self.done.get(key)

    def interrupted(self, key: str) -> dict[str, Any] | None:
        """What a unit that began but never finished recorded when it began."""
        return self.started.get(key) if key not in self.done else None

    def start(self, key: str, **data: Any) -> None:
        self.started[key] = data
        self._write({"key": key, "state": "start", "data": data})

    def finish(self, key: str, data: dict[str, Any]) -> dict[str, Any]:
        if key not in self.done:
            self._order.append(key)
        self.done[key] = data
        self.started.pop(key, None)
        self._write({"key": key, "state": "done", "data": data})
        return data

    def items(self, prefix: str = "") -> Iterator[tuple[str, dict[str, Any]]]:
        """Completed units whose key starts with `prefix`, in completion order."""
        for key in self._order:
            if key.startswith(prefix):
                yield key, self.done[key]

    def _write(self, entry: dict[str, Any]) -> None:
        self._file.write(json.dumps(entry, sort_keys=True) + "\n")
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> Ledger:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()
