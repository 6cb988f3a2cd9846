"""One invocation of `expres experiment`: the run directory, the services, the progress bar, the outputs."""

from __future__ import annotations

import argparse
import gzip
import json
import shlex
import sys
import time
from collections import Counter
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from expres.clients.runner.config import ExperimentConfig
from expres.clients.runner.experiment import Experiment
from expres.clients.runner.ledger import ExperimentError, Ledger
from expres.clients.runner.report import write_report
from expres.clients.runner.results import build_results
from expres.clients.runner.stack import RunStack, ServiceError
from expres.clients.supervisor import sigterm_as_interrupt


def default_run_id(config: ExperimentConfig) -> str:
    stamp = datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")
    kind = config.preset if config.sweep is None else f"{config.preset}-sweep-{config.sweep}"
    return f"{kind}-{stamp}"


def prepare_run_dir(run_dir: Path, config: ExperimentConfig) -> bool:
    """Creates the run directory or checks that an existing one ran the same protocol; True: resuming."""
    config_path = run_dir / "config.json"
    if config_path.exists():
        recorded = json.loads(config_path.read_text())
        if recorded.get("fingerprint") != config.fingerprint():
            raise SystemExit(
                f"{run_dir} holds a run with another protocol (fingerprint {recorded.get('fingerprint')}, "
                f"this one {config.fingerprint()}); pick another --run-id"
            )
        return True
    run_dir.mkdir(parents=True, exist_ok=True)
    config_path.write_text(
        json.dumps({"fingerprint": config.fingerprint(), "config": config.to_dict()}, indent=1)
    )
    return False


def run_experiment(config: ExperimentConfig, args: argparse.Namespace) -> int:
    run_id = args.run_id or default_run_id(config)
    run_dir = args.reports_dir / run_id
    resuming = prepare_run_dir(run_dir, config)
    command = (
        shlex.join(["expres", *sys.argv[1:]]) if sys.argv[1:2] == ["experiment"] else "expres experiment"
    )
    started = time.monotonic()
    started_at = datetime.now(timezone.utc).isoformat(timespec="seconds")
    ledger = Ledger(run_dir / "units.jsonl")
    invocation = sum(1 for _ in ledger.items("run/invocation/"))
    print(
        f"[experiment] run {run_id} in {run_dir}" + (" (resuming)" if resuming else ""),
        file=sys.stderr,
        flush=True,
    )
    stack = RunStack(
        args.inference_url,
        args.memory_url,
        args.state_dir / run_id / "services",
        start=args.services,
        extra_env={
            **({"EXPRES_API_KEY": args.api_key} if args.api_key else {}),
            "EXPRES_STEERING": config.steering_mode,
            **{f"EXPRES_STEERING_{name.upper()}": str(value) for name, value in config.steering.items()},
        },
    )
    experiment: Experiment | None = None
    owned = False
    status = 1
    try:
        with (
            sigterm_as_interrupt(),
            stack as endpoints,
            _clients(endpoints, endpoints.api_key or args.api_key) as (
                inference,
                memory,
            ),
        ):
            owned = endpoints.owned
            if not owned:  # --services auto found a stack already running: say whose services these are
                print(
                    f"[experiment] using the services already running at {endpoints.inference_url} and "
                    f"{endpoints.memory_url} (not started by this run; --services always starts its own)",
                    file=sys.stderr,
                    flush=True,
                )
            experiment = Experiment(config, run_id, run_dir, inference, memory, ledger)
            experiment.timings["service_start_s"] = round(stack.startup_s, 2)
            _check_memory_holds_run(ledger, memory)
            with _progress_bar(experiment.total_units(), disabled=args.no_progress) as advance:
                experiment.progress = advance
                experiment.run()
            status = 0
            if owned:
                experiment.notes.extend(audit_notes(memory, run_dir))
    except (ExperimentError, ServiceError) as exc:
        print(f"[experiment] stopped: {exc}", file=sys.stderr, flush=True)
    except KeyboardInterrupt:
        print(
            "[experiment] interrupted; rerun with --run-id " + run_id + " to resume",
            file=sys.stderr,
            flush=True,
        )
        status = 130
    finally:
        notes = experiment.notes if experiment else []
        timings = experiment.timings if experiment else {}
        ledger.finish(
            f"run/invocation/{invocation}",
            {
                "started_at": started_at,
                "duration_s": round(time.monotonic() - started, 1),
                "status": status,
                "services_owned": owned,
                "timings": timings,
                "notes": notes,
            },
        )
        results = build_results(ledger, config, run_id, command, notes)
        ledger.close()
        (run_dir / "results.json").write_text(json.dumps(results, indent=1))
        written = write_report(results, run_dir)
        print(f"[experiment] wrote {', '.join(str(p) for p in written)}", file=sys.stderr, flush=True)
    return status


def report_only(run_dir: Path) -> int:
    plain, packed = run_dir / "results.json", run_dir / "results.json.gz"  # packed: scripts/pack_report.py
    if not plain.is_file() and packed.is_file():
        results = json.loads(gzip.decompress(packed.read_bytes()))
    else:
        results = json.loads(plain.read_text())
    for path in write_report(results, run_dir):
        print(path)
    return 0


def _check_memory_holds_run(ledger: Ledger, memory: Any) -> None:
    """A resumed run must talk to the memory it filled (the same stack or the same state directory)."""
    for _, data in ledger.items("source/"):
        if data.get("success") and not memory.list_experiences(episode_id=data["episode_id"], limit=1).items:
            raise ExperimentError(
                f"the memory service does not hold this run's source demonstrations ({data['episode_id']}); "
                "resume against the services (or --state-dir) the run started with, or use a new --run-id"
            )
        return


AUDITED_ADAPTER_CHANGES = ("activate", "deactivate", "canary", "promote", "rollback")


def audit_notes(memory: Any, run_dir: Path) -> list[str]:
    """The memory's audit trail of the run's adapter changes (activations, deactivations, canaries and
    their decisions by hand) into `audit.json`, and one line for the report saying who made them."""
    entries: list[Any] = []
    before = None
    while True:
        page = memory.audit(limit=1000, before=before, path_prefix="/v1/adapters")
        entries.extend(page.items)
        if page.next_before is None:
            break
        before = page.next_before
    changes = [
        e
        for e in reversed(entries)  # oldest first
        if e.method == "POST" and e.path.rsplit("/", 1)[-1] in AUDITED_ADAPTER_CHANGES and e.status < 400
    ]
    (run_dir / "audit.json").write_text(json.dumps([e.model_dump(mode="json") for e in changes], indent=1))
    kinds = Counter(e.path.rsplit("/", 1)[-1] for e in changes)
    callers = Counter(f"key {e.actor!r} ({e.role}{', via ' + e.via if e.via else ''})" for e in changes)
    if not changes:
        return ["audit trail: no adapter state changes recorded"]
    return [
        f"audit trail (`audit.json`, from the memory's `GET /v1/audit`): {len(changes)} adapter state changes "
        f"({', '.join(f'{n} {kind}' for kind, n in sorted(kinds.items()))}), made by "
        + "; ".join(f"{who}: {n}" for who, n in callers.most_common())
    ]


class _clients:
    def __init__(self, endpoints: Any, api_key: str | None) -> None:
        from expres.clients.sdk import MemoryClient
        from expres.clients.sdk.inference import ExpresClient

        # Adaptations and PNG-encoded frame batches take longer than the SDK's default 10 s.
        # Raw pixels: on loopback, PNG compression would cost more CPU than the bytes it saves.
        self.inference = ExpresClient(
            endpoints.inference_url, api_key=api_key, timeout=120.0, wire_format="raw"
        )
        self.memory = MemoryClient(endpoints.memory_url, api_key=api_key, timeout=60.0)

    def __enter__(self) -> tuple[Any, Any]:
        return self.inference, self.memory

    def __exit__(self, *_: object) -> None:
        self.inference.close()
        self.memory.close()


class _progress_bar:
    def __init__(self, total: int, disabled: bool) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=total, unit="unit", dynamic_ncols=True, disable=disabled, file=sys.stderr)

    def __enter__(self) -> Any:
        def advance(description: str) -> None:
            self.bar.set_postfix_str(description[:60], refresh=False)
            self.bar.update(1)

        return advance

    def __exit__(self, *_: object) -> None:
        self.bar.close()
