"""Kill -9 the memory service mid-stream: every acknowledged insert survives and is retrievable, with its
frame; no experience is left without the frame it was sent with."""

from __future__ import annotations

import base64
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from expres.schemas.memory import FRAMES_PER_REQUEST
from tests.support.memory import experience_payload

pytestmark = pytest.mark.integration

DIM = 16
REPO_ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start_service(data_dir: Path, port: int) -> subprocess.Popen:
    env = {
        **os.environ,
        "EXPRES_DATA_DIR": str(data_dir),
        "EXPRES_EMBEDDING_DIM": str(DIM),
        "EXPRES_SUCCESS_CAPACITY": "100000",
        "EXPRES_FAILURE_CAPACITY": "100000",
        "EXPRES_LOG_LEVEL": "WARNING",
    }
    env.pop("EXPRES_API_KEY", None)
    process = subprocess.Popen(
        [sys.executable, "-m", "expres.clients.cli", "serve", "memory", "--port", str(port)],
        cwd=REPO_ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"memory service exited: {process.stderr.read().decode()[-2000:]}")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=1).status_code == 200:
                return process
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    process.kill()
    raise RuntimeError("memory service did not become ready in 60 s")


def test_acknowledged_inserts_survive_sigkill(tmp_path):
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    process = start_service(tmp_path, port)
    acknowledged: dict[int, tuple[list[float], bool]] = {}
    frames: dict[int, str] = {}  # id -> the base64 pixels it was sent with
    lock = threading.Lock()
    stop = threading.Event()
    enough = threading.Event()  # 400 inserts acknowledged: time to kill the service

    def stream(worker: int) -> None:
        rng = np.random.default_rng(worker)
        with httpx.Client(base_url=url, timeout=5) as client:
            while not stop.is_set():
                items = [
                    experience_payload(
                        rng.normal(size=DIM).tolist(),
                        success=bool(rng.random() < 0.5),
                        episode_id=f"w{worker}",
                        encoder_id="crash-encoder",
                        frame={
                            "height": 16,
                            "width": 16,
                            "data": base64.b64encode(rng.bytes(16 * 16 * 3)).decode(),
                        },
                    )
                    for _ in range(8)
                ]
                try:
                    response = client.post("/v1/experiences", json={"items": items})
                except httpx.HTTPError:
                    return  # the server died under us: this batch was never acknowledged
                assert response.status_code == 201, response.text
                with lock:
                    for item, experience_id in zip(items, response.json()["ids"], strict=True):
                        acknowledged[experience_id] = (item["embedding"], item["success"])
                        frames[experience_id] = item["frame"]["data"]
                    if len(acknowledged) >= 400:
                        enough.set()

    threads = [threading.Thread(target=stream, args=(worker,)) for worker in range(3)]
    try:
        for thread in threads:
            thread.start()
        enough.wait(30)
        process.send_signal(signal.SIGKILL)  # mid-stream: the writers are still sending
        process.wait(10)
    finally:
        stop.set()
        for thread in threads:
            thread.join(10)
        if process.poll() is None:
            process.kill()
    assert len(acknowledged) >= 400

    restarted = start_service(tmp_path, port)
    try:
        with httpx.Client(base_url=url, timeout=30) as client:
            stats = client.get("/v1/stats").json()
            in_sqlite = {
                placement: client.get("/v1/experiences", params={"placement": placement, "limit": 1}).json()[
                    "total"
                ]
                for placement in ("success", "failure")
            }
            # The index (stats counts) is in step with SQLite (listing totals) after the restart.
            assert {b: stats["buffers"][b]["count"] for b in ("success", "failure")} == in_sqlite
            assert stats["total"] >= len(acknowledged)
            assert stats["frames"] == stats["total"]  # each experience committed with its frame
            ids = sorted(acknowledged)
            for buffer, success in (("success", True), ("failure", False)):
                wanted = [i for i in ids if acknowledged[i][1] == success]
                for start in range(0, len(wanted), 256):
                    chunk = wanted[start : start + 256]
                    response = client.post(
                        "/v1/retrieve",
                        json={
                            "queries": [acknowledged[i][0] for i in chunk],
                            "encoder_id": "crash-encoder",
                            "k": 1,
                            "buffers": [buffer],
                        },
                    )
                    assert response.status_code == 200, response.text
                    top = [result[buffer]["hits"][0] for result in response.json()["results"]]
                    assert [hit["id"] for hit in top] == chunk
                    assert all(hit["similarity"] == pytest.approx(1.0, abs=1e-5) for hit in top)
            for start in range(0, len(ids), FRAMES_PER_REQUEST):
                chunk = ids[start : start + FRAMES_PER_REQUEST]
                stored = client.post("/v1/experiences/frames", json={"ids": chunk}).json()
                assert stored["missing"] == []
                assert {f["id"]: f["frame"]["data"] for f in stored["frames"]} == {
                    i: frames[i] for i in chunk
                }
    finally:
        restarted.terminate()
        restarted.wait(15)
