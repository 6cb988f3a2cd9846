"""Pack experiment reports for git: the per-episode files compressed, the readable ones as they are.

    python scripts/pack_report.py reports/RUN_ID [...]

A report directory keeps `results.md`, `config.json` and the figures as written. Its per-episode data
goes in gzip: `results.json` (every rollout, what `expres experiment --report-only` rewrites the report
from) becomes `results.json.gz`, and the run's ledger `units.jsonl` (every finished unit, what a resumed
run reads) becomes `units.jsonl.gz`. Both are about a tenth of their size compressed. The gzip header
carries no time or name, so packing the same file twice gives the same bytes.
"""

from __future__ import annotations

import gzip
import sys
from pathlib import Path

PER_EPISODE = ("results.json", "units.jsonl")


def pack(report: Path) -> list[Path]:
    packed = []
    for name in PER_EPISODE:
        plain = report / name
        if not plain.is_file():
            continue
        target = plain.with_name(name + ".gz")
        with target.open("wb") as raw, gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0) as out:
            out.write(plain.read_bytes())
        plain.unlink()
        packed.append(target)
    return packed


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__, file=sys.stderr)
        return 2
    for directory in map(Path, argv):
        if not (directory / "results.md").is_file():
            print(f"{directory}: not a report directory (no results.md)", file=sys.stderr)
            return 2
        for path in pack(directory):
            print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
