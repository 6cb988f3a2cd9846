"""`expres bench sim`: physics and rendering figures side by side."""

import json

from expres.clients.cli import main


def test_bench_sim_reports_side_by_side(capsys):
    assert main(["bench", "sim", "--steps", "20", "--expert-seeds", "0", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    # Figures, not their order: which is faster is the bench's to show, and a loaded machine can flip it.
    assert report["physics_steps_per_s"] > 0 and report["rendered_steps_per_s"] > 0
    assert report["ms_per_frame"]["full"] > 0 and report["ms_per_frame"]["fast"] > 0
