"""`expres bench NAME`: every benchmark of the project, in one place (argparse only at import).

Each benchmark prints its figures side by side in one run (speed targets are ratios, never timed test
assertions); the handlers import torch, MuJoCo or the services when they run.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING

from expres.schemas.jobs import CanaryRule as CanaryRuleDefaults
from expres.services.common.serve import set_torch_threads

if TYPE_CHECKING:
    from expres.clients.cli import CommandTree


def _bench_memory(args: argparse.Namespace) -> int:
    from expres.services.benchmarks.memory import run_benchmark

    return run_benchmark(args)


def _bench_inference(args: argparse.Namespace) -> int:
    from expres.services.benchmarks.inference import run_benchmark

    return run_benchmark(args)


def _bench_flood(args: argparse.Namespace) -> int:
    from expres.services.benchmarks.flood import run_benchmark

    return run_benchmark(args)


def _bench_trainer(args: argparse.Namespace) -> int:
    from expres.services.benchmarks.trainer import run_benchmark

    return run_benchmark(args)


def _bench_faults(args: argparse.Namespace) -> int:
    from expres.services.benchmarks.faults import run_benchmark

    return run_benchmark(args)


def _bench_fleet(args: argparse.Namespace) -> int:
    from expres.services.benchmarks.fleet import run_benchmark

    return run_benchmark(args)


def _bench_policy(args: argparse.Namespace) -> int:
    set_torch_threads(args.threads)
    from expres.services.benchmarks.policy import format_policy_benchmark, run_policy_benchmark

    result = run_policy_benchmark(
        Path(args.checkpoint) if args.checkpoint else None, iterations=args.iterations
    )
    print(json.dumps(result, indent=2) if args.json else format_policy_benchmark(result))
    return 0


def _bench_canary(args: argparse.Namespace) -> int:
    from expres.schemas.jobs import CanaryRule
    from expres.services.benchmarks.canary import format_canary_benchmark, run_canary_benchmark

    rule = CanaryRule(
        min_episodes=args.min_episodes,
        max_episodes=args.max_episodes,
        promote_at=args.promote_at,
        rollback_at=args.rollback_at,
        at_cap=args.at_cap,
    )
    result = run_canary_benchmark(rule, args.incumbent, args.runs, args.seed)
    print(json.dumps(result, indent=2) if args.json else format_canary_benchmark(result))
    return 0


def _fault_scenarios(value: str) -> list[str]:
    """argparse's `type` for --scenarios (it also converts the default): names of `faults.SCENARIOS`."""
    from expres.services.benchmarks.faults import SCENARIOS

    names = list(SCENARIOS) if value == "all" else [n.strip() for n in value.split(",") if n.strip()]
    unknown = [n for n in names if n not in SCENARIOS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"unknown scenario(s) {unknown}; choose from {', '.join(SCENARIOS)}")
    return names


def _bench_sim(args: argparse.Namespace) -> int:
    if args.steps < 1:
        raise SystemExit(f"error: --steps must be >= 1, got {args.steps}")
    from expres.services.benchmarks.sim import run_benchmark

    report = run_benchmark(args.steps, args.expert_seeds, progress=None if args.json else print)
    if args.json:
        print(json.dumps(report))
    return 0


def register(tree: CommandTree) -> None:
    bench = tree.bench(
        "memory",
        "insert throughput, retrieve latency (in-process, HTTP, numpy), quantised and IVF recall",
        _bench_memory,
    )
    bench.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    bench.add_argument(
        "--sizes",
        default="50,10000,100000",
        help="buffer sizes N for the exact retrieval figures (comma-separated)",
    )
    bench.add_argument(
        "--approx-sizes",
        default="1000000",
        help="buffer sizes for the IVF index (comma-separated; empty string skips; 10^6 takes minutes)",
    )
    bench.add_argument(
        "--ivf-nlist", type=int, default=None, help="IVF cells (default 4 sqrt(N), at most 2048)"
    )
    bench.add_argument("--dim", type=int, default=1024, help="embedding dimension")
    bench.add_argument("--queries", type=int, default=200, help="timed queries per figure")
    bench.add_argument(
        "--inserts", type=int, default=2048, help="experiences inserted for the throughput figure"
    )
    bench.add_argument("--seed", type=int, default=0)
    bench.add_argument(
        "--real-episodes",
        type=int,
        default=0,
        help="also measure the quantised indexes' recall@5 on real frames: this many noisy expert episodes "
        "per task in target and in source, embedded by the shipped encoder (32: ~10^4 frames, minutes); "
        "0 skips",
    )

    bench = tree.bench(
        "fleet",
        "PostgreSQL + 2 memory, 2 inference, 2 trainer replicas under robot processes, beside one SQLite "
        "node; then the memory's scale figures on PostgreSQL",
        _bench_fleet,
    )
    bench.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    bench.add_argument("--robots", type=int, default=16, help="robot processes (the real SDK)")
    bench.add_argument("--seconds", type=float, default=30.0, help="load duration per layout")
    bench.add_argument("--jobs", type=int, default=4, help="adaptation jobs queued during the load")
    bench.add_argument("--checkpoint", default=None, help="checkpoint directory (default: the shipped one)")
    bench.add_argument(
        "--scale",
        default="10000,100000,1000000",
        help="experience counts for the PostgreSQL scale figures (comma-separated; empty skips; 10^6 "
        "takes several minutes and ~5 GB of disk)",
    )
    bench.add_argument("--dim", type=int, default=1024, help="embedding dimension of the scale figures")
    bench.add_argument("--scale-only", action="store_true", help="only the scale figures, no fleet load")

    bench = tree.bench(
        "inference",
        "/v1/act latency (1 client) and throughput (8 clients) over loopback vs in-process",
        _bench_inference,
    )
    bench.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    bench.add_argument("--checkpoint", default=None, help="checkpoint directory (default: the shipped one)")
    bench.add_argument("--requests", type=int, default=200, help="timed requests for the 1-client figures")
    bench.add_argument("--clients", type=int, default=8, help="concurrent clients for the throughput figure")
    bench.add_argument(
        "--sites", type=int, default=4, help="sites (one adapter each) of the mixed-adapter arm; 0: skip it"
    )
    bench.add_argument("--seconds", type=float, default=10.0, help="duration of each throughput run")
    bench.add_argument("--image-size", type=int, default=224, help="side of the square test frames")
    bench.add_argument(
        "--encoding",
        choices=("raw", "png"),
        default="raw",
        help="how frames are sent: raw pixels, as a camera gives them and the in-process baseline takes "
        "them (default), or PNG, whose decoding the server pays and the baseline does not",
    )
    bench.add_argument(
        "--threads", type=int, default=1, help="torch threads of the service and of the in-process baseline"
    )
    bench.add_argument(
        "--runs",
        type=int,
        default=1,
        help="repeat the measurement on the same services; prints each run and the median and range "
        "of the two target figures (this VM's run-to-run noise is several percent)",
    )
    bench.add_argument(
        "--workers",
        type=int,
        default=None,
        help="batch workers of the service (default: its EXPRES_BATCH_WORKERS default)",
    )

    bench = tree.bench(
        "adapt",
        "wall time of one `full` adaptation on 12 demonstrations, queued to activated",
        _bench_trainer,
    )
    bench.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    bench.add_argument("--checkpoint", default=None, help="checkpoint directory (default: the shipped one)")
    bench.add_argument("--demonstrations", type=int, default=12, help="demonstrations posted before adapting")
    bench.add_argument(
        "--failures", type=int, default=3, help="failed policy episodes posted (THCL negatives)"
    )
    bench.add_argument("--frames", type=int, default=10, help="query frames per episode (one per 4 actions)")
    bench.add_argument("--method", default="full", help="adaptation method")
    bench.add_argument(
        "--override", action="append", default=[], metavar="NAME=JSON", help="hyper-parameter override"
    )
    bench.add_argument("--timeout", type=float, default=600.0, help="give up after this many seconds")

    bench = tree.bench(
        "faults",
        "crashes, shutdowns, a full disk and adapter swaps under load: requests, failures, recovery",
        _bench_faults,
    )
    bench.add_argument("--json", action="store_true", help="print the results as JSON")
    bench.add_argument("--checkpoint", default=None, help="checkpoint directory (default: the shipped one)")
    bench.add_argument(
        "--scenarios",
        type=_fault_scenarios,
        default="all",
        help="comma-separated scenario names (default: all; a wrong name is answered with the list)",
    )
    bench.add_argument("--robots", type=int, default=8, help="concurrent robots / clients / writers")
    bench.add_argument("--swaps", type=int, default=20, help="activate + deactivate pairs")

    bench = tree.bench(
        "flood",
        "one robot flooding beside seven normal ones, per-key rate limits on and off: the normal robots' "
        "act p50/p99 and acknowledged outcomes, quiet and during the flood",
        _bench_flood,
    )
    bench.add_argument("--robots", type=int, default=7, help="normal robots")
    bench.add_argument("--flood-threads", type=int, default=4, help="threads of the flooding robot")
    bench.add_argument("--seconds", type=float, default=20.0, help="length of each phase")
    bench.add_argument(
        "--repeats", type=int, default=3, help="alternating quiet/flood phases per stack (medians reported)"
    )
    bench.add_argument(
        "--rate-limits",
        default=None,
        metavar="JSON",
        help="the limits of the limited phases, as EXPRES_RATE_LIMITS (default: the services' defaults)",
    )
    bench.add_argument("--json", default=None, help="also write the figures to this file")

    bench = tree.bench(
        "policy", "embed + act_from_embedding latency (batch 1) and throughput (8, 32)", _bench_policy
    )
    bench.add_argument("--checkpoint", help="checkpoint directory (default: the shipped one)")
    bench.add_argument("--iterations", type=int, default=100)
    bench.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    bench.add_argument("--json", action="store_true", help="print the figures as one JSON object")

    bench = tree.bench(
        "canary",
        "the canary rule's promotion and rollback rates by simulation, per candidate quality",
        _bench_canary,
    )
    defaults = CanaryRuleDefaults()
    bench.add_argument("--runs", type=int, default=600, help="simulated canaries per candidate quality")
    bench.add_argument("--incumbent", type=float, default=0.47, help="the incumbent's success rate")
    bench.add_argument("--min-episodes", type=int, default=defaults.min_episodes)
    bench.add_argument("--max-episodes", type=int, default=defaults.max_episodes)
    bench.add_argument("--promote-at", type=float, default=defaults.promote_at)
    bench.add_argument("--rollback-at", type=float, default=defaults.rollback_at)
    bench.add_argument("--at-cap", choices=("incumbent", "leader"), default=defaults.at_cap)
    bench.add_argument("--seed", type=int, default=1)
    bench.add_argument("--json", action="store_true", help="print one JSON object")

    bench = tree.bench("sim", "simulator speed: control steps/s and ms per frame, side by side", _bench_sim)
    bench.add_argument("--json", action="store_true", help="print one JSON object")
    bench.add_argument("--steps", type=int, default=300, help="control steps per timing")
    bench.add_argument(
        "--expert-seeds",
        type=int,
        default=50,
        help="also run each task's expert on this many seeds in source and target (0: skip)",
    )
