"""The robot's install: `pip install "expres-vla[client]"` in a clean virtual environment (made by
`scripts/setup.sh` in `.venv-client`) holds no torch, FAISS, MuJoCo or FastAPI, and its SDK drives a
running inference service: act, outcome, and a typed error for a repeated outcome."""

from __future__ import annotations

import json
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from expres.clients.supervisor import LocalStack
from tests.support.policy import EMBED_DIM, INSTRUCTION, make_tiny_checkpoint

pytestmark = [pytest.mark.integration]
CLIENT_PYTHON = Path(__file__).resolve().parents[2] / ".venv-client" / "bin" / "python"

ROBOT = """
import json, sys
import numpy as np
from expres.clients.sdk import Conflict, ExpresClient

url = sys.argv[1]
with ExpresClient(url, api_key="robot-key") as robot:
    frame = np.zeros((64, 64, 3), np.uint8)
    chunk = robot.act(sys.argv[2], frame, episode_id="robot-ep", step_index=0)
    with robot.act_stream() as stream:  # the same query over the websocket, frames as raw bytes
        streamed = stream.act(sys.argv[2], frame, episode_id="robot-ep", step_index=0)
    outcome = robot.report_outcome("robot-ep", success=True, executed_actions=np.zeros((4, 7)), task="cube")
    try:  # an outcome is reported once
        robot.report_outcome("robot-ep", success=True, executed_actions=np.zeros((4, 7)), task="cube")
        refused = None
    except Conflict as exc:
        refused = exc.status_code
print(json.dumps({"shape": np.asarray(chunk.actions).shape, "stored": len(outcome.experience_ids),
                  "refused": refused, "streamed_same": streamed.actions == chunk.actions}))
"""


def run_client(*args: str) -> subprocess.CompletedProcess[str]:
    if not CLIENT_PYTHON.is_file():
        pytest.fail(f"{CLIENT_PYTHON} is missing: ./scripts/setup.sh makes the client-only environment")
    return subprocess.run([str(CLIENT_PYTHON), *args], capture_output=True, text=True, timeout=120, cwd="/")


def test_the_client_install_has_no_server_or_simulator_dependency() -> None:
    code = (
        "import importlib.util, json\n"
        "print(json.dumps({m: importlib.util.find_spec(m) is not None "
        "for m in ('torch', 'faiss', 'mujoco', 'fastapi', 'httpx', 'expres.clients.sdk')}))"
    )
    answer = run_client("-c", code)
    assert answer.returncode == 0, answer.stderr
    found = json.loads(answer.stdout)
    assert found == {
        "torch": False,
        "faiss": False,
        "mujoco": False,
        "fastapi": False,
        "httpx": True,
        "expres.clients.sdk": True,
    }


def test_the_client_install_names_no_common_top_level_package() -> None:
    """Every module the distribution installs lives under `expres`: a robot's own `schemas`, `clients` or
    `services` package (common names) is neither shadowed nor overwritten."""
    code = (
        "import importlib.metadata, importlib.util, json\n"
        "tops = {f.parts[0] for f in importlib.metadata.files('expres-vla') if f.suffix == '.py'}\n"
        "bare = [m for m in ('schemas', 'clients', 'services') if importlib.util.find_spec(m)]\n"
        "print(json.dumps({'tops': sorted(tops), 'bare': bare}))"
    )
    answer = run_client("-c", code)
    assert answer.returncode == 0, answer.stderr
    assert json.loads(answer.stdout) == {"tops": ["expres"], "bare": []}


@pytest.fixture(scope="module")
def inference_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    root = tmp_path_factory.mktemp("client-install")
    env = {
        "EXPRES_CHECKPOINT": str(make_tiny_checkpoint(root / "checkpoint")),
        "EXPRES_EMBEDDING_DIM": str(EMBED_DIM),
        "EXPRES_API_KEY": "robot-key",
        "EXPRES_AUTO_ADAPT": "false",
    }
    with LocalStack(root, env) as stack:
        stack.memory.start(wait_for="/readyz")
        yield stack.service("inference").start(wait_for="/readyz").url


def test_the_client_install_drives_a_running_service(inference_url: str) -> None:
    answer = run_client("-c", ROBOT, inference_url, INSTRUCTION)
    assert answer.returncode == 0, answer.stderr
    result = json.loads(answer.stdout)
    assert result["shape"][1] == 7 and result["stored"] >= 1 and result["refused"] == 409
    assert result["streamed_same"]
