"""Calibrate the paired OOD presets: the base policy's success on milder copies of each shift.

Each OOD preset is `target` plus one knob. A candidate at scale s moves every number the preset changes
a fraction s of the way from `target` to the preset's shift (colours, sizes, reflectance; s = 1 is the
preset itself); a field that is not a number (a texture kind, a shape variant) takes the preset's value
at every scale. The base policy is evaluated on each candidate and, on the same layouts, on `target`
for the paired task, so a scale can be picked whose base rate is about half the task's target rate.

    python scripts/calibrate_ood.py --scales 0.25,0.5,0.75 --episodes 30 --seed 300000

Layouts from --seed on are calibration layouts: no report evaluates, demonstrates or attempts on them
(the experiment's seed plan starts at 1,000,000). The table it prints is what the domain files cite.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

from expres.clients.runner.config import OOD_DOMAIN
from expres.clients.sim.domains import DomainSpec, load_domain
from expres.clients.sim.objects import DEFAULT_LOOK

Json = Any


def _default_style(role: str) -> dict[str, Json]:
    look = DEFAULT_LOOK[role]
    return {
        "colour": list(look.colour),
        "label_colour": list(look.label_colour or look.colour),
        "variant": None,
        "size_scale": 1.0,
        "height_scale": 1.0,
    }


def _blend(start: Json, end: Json, scale: float) -> Json:
    """`start` moved a fraction `scale` towards `end`: numbers and equal-length lists of numbers blend,
    mappings blend key by key, anything else is taken from `end`."""
    if isinstance(end, bool) or isinstance(start, bool):
        return end
    if isinstance(start, int | float) and isinstance(end, int | float):
        return round(float(start) + scale * (float(end) - float(start)), 4)
    if isinstance(start, list | tuple) and isinstance(end, list | tuple) and len(start) == len(end):
        return [_blend(a, b, scale) for a, b in zip(start, end, strict=True)]
    if isinstance(start, dict) and isinstance(end, dict):
        return {key: _blend(start.get(key), value, scale) for key, value in end.items()}
    return end


def interpolated(start: DomainSpec, end: DomainSpec, scale: float) -> dict[str, Json]:
    """The fields of a domain `scale` of the way from `start` to `end` (see the module docstring)."""
    a = start.model_dump(mode="json")
    b = end.model_dump(mode="json")
    # An object the start leaves at its default look starts from that look, not from nothing.
    for role in b.get("objects", {}):
        base = _default_style(role)
        base.update({k: v for k, v in a.get("objects", {}).get(role, {}).items() if v is not None})
        a.setdefault("objects", {})[role] = base
    blended = _blend(a, b, scale)
    blended["name"] = f"{end.name}-x{scale:g}"
    blended["description"] = f"{end.description} (scale {scale:g} of its shift from {start.label})"
    return blended


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scales", default="0.25,0.5,0.75", help="comma-separated fractions of each shift")
    parser.add_argument("--presets", default=",".join(OOD_DOMAIN.values()))
    parser.add_argument("--start", default="target", help="the domain every preset extends")
    parser.add_argument("--end-version", type=int, default=2, help="the preset version whose shift is scaled")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=300_000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None, help="write the rows as JSON here")
    args = parser.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    from expres.services.workflows.evaluation import evaluate

    scales = [float(s) for s in args.scales.split(",")]
    presets = args.presets.split(",")
    task_for = {domain: task for task, domain in OOD_DOMAIN.items()}
    start = load_domain(args.start)
    rows: list[dict[str, Json]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for preset in presets:
            task = task_for[preset]
            end = load_domain(f"{preset}@{args.end_version}")
            base = evaluate([task], start.label, args.episodes, seed=args.seed, workers=args.workers)
            target_wins = base["results"][task]["successes"]
            print(f"{preset:<16} {task:<22} {start.label:<14} {target_wins:>3}/{args.episodes}", flush=True)
            row: dict[str, Json] = {"preset": preset, "task": task, "target": target_wins, "scales": {}}
            for scale in scales:
                path = Path(tmp) / f"{preset}-x{scale:g}.json"
                path.write_text(json.dumps(interpolated(start, end, scale)))
                result = evaluate([task], str(path), args.episodes, seed=args.seed, workers=args.workers)
                wins = result["results"][task]["successes"]
                row["scales"][str(scale)] = wins
                print(
                    f"{preset:<16} {task:<22} {'x' + format(scale, 'g'):<14} {wins:>3}/{args.episodes}",
                    flush=True,
                )
            rows.append(row)
    if args.out is not None:
        args.out.write_text(
            json.dumps({"episodes": args.episodes, "seed": args.seed, "rows": rows}, indent=2)
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
