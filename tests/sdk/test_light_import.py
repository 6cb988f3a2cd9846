"""The SDK imports with only its light dependencies: a robot need not install torch or a server."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

HEAVY = [
    "torch",
    "fastapi",
    "starlette",
    "uvicorn",
    "mujoco",
    "faiss",
    "sqlalchemy",
    "peft",
    "safetensors",
    "expres.services",
]
ROOT = Path(__file__).resolve().parents[2]

_PROBE = textwrap.dedent(
    """
    import importlib.abc, json, sys

    HEAVY = set(json.loads(sys.argv[1]))

    class RefuseHeavy(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if any(name == heavy or name.startswith(heavy + ".") for heavy in HEAVY):
                raise ImportError(f"the SDK must not import {name}")
            return None

    sys.meta_path.insert(0, RefuseHeavy())
    import expres.clients.sdk
    from expres.clients.sdk import *  # noqa: F403
    for name in expres.clients.sdk.__all__:
        getattr(expres.clients.sdk, name)
    import expres.clients.sdk.testing
    print(json.dumps(sorted(sys.modules)))
    """
)


def test_sdk_imports_without_heavy_modules() -> None:
    result = subprocess.run(
        [sys.executable, "-c", _PROBE, json.dumps(HEAVY)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    modules = json.loads(result.stdout.strip().splitlines()[-1])
    # Top-level names, and for our namespace the package under it (`expres.services`).
    loaded = {m.split(".")[0] for m in modules} | {".".join(m.split(".")[:2]) for m in modules}
    assert "httpx" in loaded and "pydantic" in loaded  # the probe did import the SDK
    assert not loaded & set(HEAVY)
    # Optional ones load only when used: PNG encoding (Pillow) and the OpenVLA contract (json_numpy).
    assert not loaded & {"PIL", "json_numpy"}


def test_the_probe_catches_a_heavy_import() -> None:
    """The blocker works: importing a blocked package from the probe fails."""
    probe = _PROBE.replace("import expres.clients.sdk\n", "import expres.clients.sdk\nimport sqlalchemy\n", 1)
    result = subprocess.run(
        [sys.executable, "-c", probe, json.dumps(HEAVY)], capture_output=True, text=True, cwd=ROOT, timeout=60
    )
    assert result.returncode != 0 and "must not import sqlalchemy" in result.stderr
