"""HTTPS when a certificate is configured: the memory service served by uvicorn with a self-signed
certificate; the SDK verifies certificates by default and accepts this one only when told its CA."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from expres.clients.sdk import MemoryClient, TransportError
from expres.services.common.serve import run_service
from expres.services.common.settings import ServiceSettings

pytestmark = pytest.mark.integration


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


@pytest.fixture
def certificate(tmp_path: Path) -> tuple[Path, Path]:
    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl command to make a certificate")
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=127.0.0.1"]
        + ["-addext", "subjectAltName=IP:127.0.0.1", "-keyout", str(key), "-out", str(cert)],
        check=True,
        capture_output=True,
    )
    return cert, key


def test_the_memory_service_speaks_https_with_a_configured_certificate(
    tmp_path: Path, certificate: tuple[Path, Path]
) -> None:
    cert, key = certificate
    port = _free_port()
    env = {
        **os.environ,
        "EXPRES_DATA_DIR": str(tmp_path / "data"),
        "EXPRES_TLS_CERTFILE": str(cert),
        "EXPRES_TLS_KEYFILE": str(key),
    }
    child = subprocess.Popen(
        [sys.executable, "-m", "expres.clients.cli", "serve", "memory", "--port", str(port)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    url = f"https://127.0.0.1:{port}"
    try:
        with MemoryClient(url, verify=str(cert), retries=0) as memory:
            deadline = time.monotonic() + 60
            while True:
                try:
                    assert memory.healthz().status == "ok"
                    break
                except TransportError:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.2)
        with MemoryClient(url, retries=0) as unverified, pytest.raises(TransportError, match="CERTIFICATE"):
            unverified.healthz()  # the default checks the certificate against the system's authorities
    finally:
        child.terminate()
        child.wait(timeout=30)


def test_half_a_tls_pair_is_refused_naming_the_missing_file(tmp_path: Path) -> None:
    (tmp_path / "cert.pem").write_text("x")
    with pytest.raises(ValueError, match="tls_keyfile is missing"):
        ServiceSettings(tls_certfile=tmp_path / "cert.pem")
    with pytest.raises(ValueError, match="tls_certfile: no file at"):
        ServiceSettings(tls_certfile=tmp_path / "nope.pem", tls_keyfile=tmp_path / "cert.pem")


def test_a_service_without_a_key_refuses_to_listen_beyond_loopback(
    capsys: pytest.CaptureFixture[str],
) -> None:
    def never(_: ServiceSettings) -> None:
        raise AssertionError("the app must not be built")

    settings = ServiceSettings(host="0.0.0.0")
    assert run_service("memory", settings, never) == 2  # type: ignore[arg-type]
    assert "has no key" in capsys.readouterr().err
