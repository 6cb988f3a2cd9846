"""The tiny checkpoint `expres bench policy` is timed on (tests/support/policy.py's)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.support.policy import make_tiny_checkpoint


@pytest.fixture
def tiny_checkpoint(tmp_path: Path) -> Path:
    return make_tiny_checkpoint(tmp_path / "tiny")
