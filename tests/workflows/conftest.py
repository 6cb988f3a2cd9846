"""The tiny policy the sweep's records are embedded with (tests/support/policy.py's checkpoint)."""

from __future__ import annotations

from pathlib import Path

import pytest

from expres.services.policy.embedded import EmbeddedPolicy, load_policy
from tests.support.policy import make_tiny_checkpoint


@pytest.fixture
def tiny_checkpoint(tmp_path: Path) -> Path:
    return make_tiny_checkpoint(tmp_path / "tiny")


@pytest.fixture
def tiny_policy(tiny_checkpoint: Path) -> EmbeddedPolicy:
    return load_policy(tiny_checkpoint)
