"""Reports in git: per-episode data packed (scripts/pack_report.py), and a packed report rewritten from
its `results.json.gz` as from the plain file."""

from __future__ import annotations

import gzip
import importlib.util
import shutil
import subprocess
from pathlib import Path

from expres.clients.runner.run import report_only

ROOT = Path(__file__).resolve().parents[2]
DATA = Path(__file__).parent / "data" / "small_results.json"
LIMIT_BYTES = 300_000  # the largest figure is ~140 KB; a plain per-episode file is 0.2-1.4 MB


def _pack_module():
    spec = importlib.util.spec_from_file_location("pack_report", ROOT / "scripts" / "pack_report.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_packed_report_is_rewritten_as_from_the_plain_one(tmp_path: Path) -> None:
    plain, packed = tmp_path / "plain", tmp_path / "packed"
    for directory in (plain, packed):
        directory.mkdir()
        shutil.copy(DATA, directory / "results.json")
        (directory / "units.jsonl").write_text('{"key": "a"}\n')
    assert report_only(plain) == 0
    shutil.copy(plain / "results.md", packed / "results.md")
    written = _pack_module().pack(packed)
    assert sorted(p.name for p in written) == ["results.json.gz", "units.jsonl.gz"]
    assert not (packed / "results.json").exists() and not (packed / "units.jsonl").exists()
    assert gzip.decompress((packed / "units.jsonl.gz").read_bytes()) == b'{"key": "a"}\n'
    (packed / "results.md").unlink()
    assert report_only(packed) == 0
    assert (packed / "results.md").read_text() == (plain / "results.md").read_text()


def test_packing_twice_gives_the_same_bytes(tmp_path: Path) -> None:
    pack = _pack_module().pack
    first = []
    for name in ("one", "two"):
        (tmp_path / name).mkdir()
        shutil.copy(DATA, tmp_path / name / "results.json")
        first.append(pack(tmp_path / name)[0].read_bytes())
    assert first[0] == first[1]


def test_reports_in_git_hold_no_unpacked_per_episode_file() -> None:
    tracked = subprocess.run(
        ["git", "ls-files", "reports"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    assert [f for f in tracked if f.endswith(("/results.json", "/units.jsonl"))] == []
    assert [f for f in tracked if (ROOT / f).stat().st_size > LIMIT_BYTES] == []
