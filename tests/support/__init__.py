"""Helpers shared by more than one test suite; a suite's own helpers stay in its conftest. `policy`: the
tiny checkpoint, its adapters and encoded frames; `memory`: the real memory app and what the tests store
in it; `services`: the memory and inference apps wired together in-process; `trainer`: stored episodes
and a recording reporter; `transport`: a scripted httpx transport; `waiting`: polling until a condition
holds; `processes`: child processes as /proc shows them; `pooled_policy`: a second policy backend."""
