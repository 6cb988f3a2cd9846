"""`expres bench faults`: the stack's failure modes under load, on the three services as child processes.

Each scenario is a function that starts what it needs (`expres.clients.supervisor.LocalStack`), drives load
through the real SDK from threads, injects one fault, and returns a `FaultResult`: what was sent, what
failed, what was refused and retried, how long recovery took, and the named invariants it checked. The
integration tests (`tests/integration/test_faults.py`) run the same functions with a tiny checkpoint and
assert the invariants; this command runs them with the shipped checkpoint and prints the table.
The load is `expres.services.benchmarks.robots`; this module is the scenarios, the stack helpers they
share and the table, and stays one file because each scenario reads as a whole beside the others.

Scenarios:
- `memory_kill`: kill -9 of the memory service while robots act and report outcomes through the
  inference service. `/v1/act` must keep answering; outcome reports get 503 with `Retry-After` and the
  robot retries them (the SDK never retries a write itself); after the restart every acknowledged
  outcome is stored exactly once (a retry whose first attempt was stored gets 409, never a second copy).
- `trainer_kill`: kill -9 of the trainer holding a job; its lease expires, the second trainer claims the
  job and completes it; exactly one adapter is published for it.
- `adapter_swaps`: activation and deactivation, back and forth, while clients call `/v1/act`: no failed
  request, every answer names an adapter that exists, and its actions are the ones that adapter computes
  (an answer mixing two would sit between both references).
- `disk_full`: the memory service's data directory on a small tmpfs, filled: inserts answer 507 (or 503)
  with a message, nothing stored is damaged, writes succeed again once space returns, and a crash after
  it loses nothing acknowledged. Needs permission to mount tmpfs (root); skipped otherwise.
- `sigterm_memory`, `sigterm_inference`, `sigterm_trainer`: a shutdown under load. Requests in flight
  finish (a request cut mid-answer counts as failed; a connection refused after the shutdown does not);
  nothing acknowledged is lost; a running job goes back to the queue and the other trainer finishes it.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from expres.clients.sdk import (
    ExpresClient,
    ExpresError,
    MemoryClient,
    ServiceUnavailable,
    TransportError,
)
from expres.clients.supervisor import LocalStack, ServiceProcess
from expres.schemas.defaults import DEFAULT_SITE, EXECUTE_STEPS
from expres.schemas.inference import ActResponse
from expres.services.benchmarks.robots import (
    RobotTally,
    count_by_episode,
    cut_mid_request,
    merge_tallies,
    robots,
    stored_once,
)
from expres.services.benchmarks.trainer import INSTRUCTION, post_adaptation_data

FAST_SERVICE_ENV = {  # short polls and leases, so that recovery is measured in seconds
    "EXPRES_AUTO_ADAPT": "false",
    "EXPRES_ADAPTER_POLL_S": "0.2",
    "EXPRES_POLL_S": "0.2",
    "EXPRES_HEARTBEAT_S": "0.3",
    "EXPRES_LEASE_S": "3",
}


@dataclass
class FaultResult:
    scenario: str
    fault: str
    requests: int = 0  # requests the load sent during the scenario
    failed: int = 0  # requests that failed in a way the scenario does not allow
    refused: int = 0  # allowed refusals (503 with Retry-After, connection refused while down), retried
    recovery_s: float | None = None  # from the fault (or the restart) to the first success after it
    checks: dict[str, bool] = field(default_factory=dict)  # named invariants
    figures: dict[str, Any] = field(default_factory=dict)
    skipped: str | None = None

    @property
    def passed(self) -> bool:
        return self.skipped is None and all(self.checks.values())


def _robot_result(result: FaultResult, tally: RobotTally, stored: dict[str, Any]) -> None:
    result.requests = tally.acts + tally.outcome_attempts + len(tally.act_failures) + tally.act_refused
    result.failed = len(tally.act_failures) + len(tally.unexpected) + len(stored["missing"])
    result.refused = tally.refusals + tally.act_refused
    result.figures.update(
        acts=tally.acts,
        outcome_attempts=tally.outcome_attempts,
        acknowledged=len(tally.acknowledged),
        stored_earlier=len(tally.stored_earlier),
        abandoned=len(tally.abandoned),
        unacknowledged=len(tally.unacknowledged),
        duplicated=len(stored["duplicated"]),
        missing=len(stored["missing"]),
        connections_cut=tally.cut,
        examples=(tally.act_failures + tally.unexpected + stored["missing"])[:5],
    )
    result.checks["every acknowledged outcome stored exactly once"] = (
        not stored["missing"] and not (stored["duplicated"])
    )
    result.checks["no unexpected error"] = not tally.unexpected and not tally.unacknowledged


def _first_after(times: list[float], moment: float) -> float | None:
    later = [t for t in times if t >= moment]
    return later[0] - moment if later else None


# --- the stack -----------------------------------------------------------------------------------------
@dataclass
class FaultSettings:
    checkpoint: Path | None = None  # None: the shipped one
    service_env: dict[str, str] = field(default_factory=dict)  # e.g. EXPRES_EMBEDDING_DIM of a tiny one
    robots: int = 8
    warm_s: float = 3.0  # load before the fault
    down_s: float = 3.0  # how long a killed service stays down
    after_s: float = 4.0  # load after the restart
    swaps: int = 20  # activate + deactivate pairs
    job_overrides: dict[str, Any] = field(default_factory=dict)  # long enough to be killed mid-way
    demonstrations: int = 6
    disk_mb: int = 24


def _stack(root: Path, settings: FaultSettings, **extra: str) -> LocalStack:
    env = {**FAST_SERVICE_ENV, **settings.service_env, **extra}
    if settings.checkpoint is not None:
        env["EXPRES_CHECKPOINT"] = str(settings.checkpoint)
    return LocalStack(root, env)


def _start(stack: LocalStack, *names: str) -> dict[str, ServiceProcess]:
    started = {"memory": stack.memory.start(wait_for="/readyz")}
    for name in names:
        started[name] = stack.service(name).start(wait_for="/readyz")
    return started


def _wait(condition: Callable[[], Any], timeout_s: float, poll_s: float = 0.1) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(poll_s)
    return None


def _under_robots(
    stack: LocalStack, inference_url: str, settings: FaultSettings, fault: Callable[[], None]
) -> tuple[RobotTally, dict[str, Any], float, float]:
    """Robots acting through `inference_url`; `fault` runs after `warm_s` and returns once the service
    is back; the load goes on for `after_s`. Returns the merged tally, what is stored, when the service
    was back and how long the fault took."""
    with robots(inference_url, settings.robots) as load:
        time.sleep(settings.warm_s)
        started = time.monotonic()
        fault()
        back = time.monotonic()
        time.sleep(settings.after_s)
    tally = merge_tallies([robot.tally for robot in load])
    return tally, stored_once(stack.memory.url, tally), back, back - started


# --- scenarios -----------------------------------------------------------------------------------------
def memory_kill(root: Path, settings: FaultSettings) -> FaultResult:
    result = FaultResult("memory_kill", f"kill -9 of the memory service, {settings.robots} robots acting")
    with _stack(root, settings) as stack:
        services = _start(stack, "inference")

        def crash() -> None:
            stack.memory.kill()
            time.sleep(settings.down_s)
            stack.memory.restart(wait_for="/readyz")

        tally, stored, back, outage_s = _under_robots(stack, services["inference"].url, settings, crash)
    _robot_result(result, tally, stored)
    result.recovery_s = _first_after(tally.ack_times, back)
    result.figures.update(outage_s=outage_s)
    result.checks["/v1/act answered throughout"] = not tally.act_failures and tally.act_refused == 0
    result.checks["refusals carried Retry-After"] = tally.refusals_without_retry_after == 0
    result.checks["outcomes refused while down"] = tally.refusals > 0
    result.checks["outcomes acknowledged after the restart"] = result.recovery_s is not None
    return result


def _queue_job(inference_url: str, settings: FaultSettings) -> str:
    with httpx.Client(base_url=inference_url, timeout=120) as api:
        post_adaptation_data(api, settings.demonstrations, failures=2, frames=6)
        answer = api.post("/v1/adaptations", json={"method": "full", "overrides": settings.job_overrides})
        answer.raise_for_status()
        job_id: str = answer.json()["id"]
    return job_id


def _trainer_fault(root: Path, settings: FaultSettings, graceful: bool) -> FaultResult:
    name = "sigterm_trainer" if graceful else "trainer_kill"
    fault = "SIGTERM of the trainer running a job" if graceful else "kill -9 of the trainer running a job"
    result = FaultResult(name, fault)
    with _stack(root, settings) as stack:
        services = _start(stack, "inference")
        trainers = {
            worker: stack.service("trainer", EXPRES_WORKER_ID=worker).start(wait_for="/readyz")
            for worker in ("trainer-a", "trainer-b")
        }
        job_id = _queue_job(services["inference"].url, settings)
        with MemoryClient(stack.memory.url, timeout=30.0) as memory:
            running = _wait(
                lambda: (job := memory.get_job(job_id)).state == "running" and job.progress.step > 0 and job,
                timeout_s=300,
            )
            if not running:
                result.checks["the job started"] = False
                return result
            holder = running.worker_id
            faulted = time.monotonic()
            if graceful:
                trainers[holder].stop()
                result.figures["shutdown_s"] = time.monotonic() - faulted
            else:
                trainers[holder].kill()
            done = _wait(
                lambda: (job := memory.get_job(job_id)).state in ("succeeded", "failed", "cancelled") and job,
                timeout_s=600,
                poll_s=0.2,
            )
            finished = time.monotonic()
            adapters = [a for a in memory.list_adapters() if a.job_id == job_id]
        result.requests = 1
        result.recovery_s = finished - faulted if done else None
        result.failed = 0 if done and done.state == "succeeded" else 1
        result.figures.update(
            holder=holder,
            finished_by=done.worker_id if done else None,
            attempts=done.attempts if done else None,
            adapters_published=len(adapters),
        )
        result.checks["the job succeeded"] = bool(done) and done.state == "succeeded"
        result.checks["the other trainer finished it"] = bool(done) and done.worker_id not in (None, holder)
        result.checks["exactly one adapter published"] = len(adapters) == 1
    return result


def trainer_kill(root: Path, settings: FaultSettings) -> FaultResult:
    return _trainer_fault(root, settings, graceful=False)


def sigterm_trainer(root: Path, settings: FaultSettings) -> FaultResult:
    return _trainer_fault(root, settings, graceful=True)


def _serve(api: ExpresClient, adapter_id: str | None) -> None:
    if adapter_id is None:
        api.deactivate_adapter()
    else:
        api.activate_adapter(adapter_id)


def _served_by(api: ExpresClient, frame: np.ndarray, adapter_id: str | None) -> ActResponse | None:
    answer = api.act(INSTRUCTION, frame, site=DEFAULT_SITE)  # the site the bench's adapter is for
    return answer if answer.adapter_id == adapter_id else None


def adapter_swaps(root: Path, settings: FaultSettings) -> FaultResult:
    result = FaultResult(
        "adapter_swaps", f"{settings.swaps} activations + deactivations, {settings.robots} clients"
    )
    with _stack(root, settings) as stack:
        services = _start(stack, "inference", "trainer")
        url = services["inference"].url
        job_id = _queue_job(url, settings)
        with ExpresClient(url, timeout=60.0) as api:
            job = api.wait_for_adaptation(job_id, timeout=600)
            adapter = job.adapter_id
            assert adapter is not None, f"the adaptation published no adapter: {job}"
            frame = np.random.default_rng(7).integers(0, 256, size=(224, 224, 3), dtype=np.uint8)
            references: dict[str | None, np.ndarray] = {}
            for serving in (None, adapter):
                _serve(api, serving)
                answer = _wait(partial(_served_by, api, frame, serving), timeout_s=30)
                assert answer is not None, f"the inference service never served {serving}"
                references[serving] = np.asarray(answer.actions)
            answers: list[tuple[str | None, np.ndarray]] = []
            failures: list[str] = []
            stop = threading.Event()

            def client_loop() -> None:
                with ExpresClient(url, wire_format="raw", timeout=15.0, retries=0) as client:
                    while not stop.is_set():
                        try:
                            got = client.act(INSTRUCTION, frame, site=DEFAULT_SITE)
                            answers.append((got.adapter_id, np.asarray(got.actions)))
                        except ExpresError as exc:
                            failures.append(str(exc))

            threads = [threading.Thread(target=client_loop, daemon=True) for _ in range(settings.robots)]
            for thread in threads:
                thread.start()
            swap_failures = 0
            for _ in range(settings.swaps):
                for serving in (adapter, None):
                    try:
                        _serve(api, serving)
                    except ExpresError:
                        swap_failures += 1
                    time.sleep(0.1)
            stop.set()
            for thread in threads:
                thread.join(timeout=60)
    names = {a for a, _ in answers}
    unknown = [a for a in names if a not in references]
    mixed = exact = 0
    for name, actions in answers:
        if name not in references:
            continue
        own = np.abs(actions - references[name]).max()
        other = np.abs(actions - references[adapter if name is None else None]).max()
        exact += int(own == 0)
        mixed += int(own >= other)
    result.requests = len(answers) + len(failures) + 2 * settings.swaps
    result.failed = len(failures) + swap_failures + mixed + len(unknown)
    result.figures.update(
        answers=len(answers),
        by_adapter={str(n): sum(1 for a, _ in answers if a == n) for n in names},
        exact_matches=exact,
        mixed=mixed,
        reference_gap=float(np.abs(references[None] - references[adapter]).max()),
        examples=failures[:3],
    )
    result.checks["no failed request"] = not failures and swap_failures == 0
    result.checks["every answer names a served adapter"] = not unknown
    result.checks["both adapters served"] = len(names) == 2
    result.checks["no answer mixes two adapters"] = mixed == 0 and result.figures["reference_gap"] > 0
    return result


def _experiences(episode: str, count: int, dim: int, rng: np.random.Generator) -> list[dict[str, Any]]:
    return [
        {
            "embedding": rng.normal(size=dim).astype(np.float32).tolist(),
            "encoder_id": "bench-encoder",
            "instruction": INSTRUCTION,
            "instruction_tokens": [5, 17, 3],
            "task": "bench_task",
            "domain": "target",
            "episode_id": episode,
            "step_index": EXECUTE_STEPS * i,
            "action_chunk": [[0.01, 0.0, -0.01, 0.0, 0.0, 0.02, 1.0]] * 4,
            "state": [0.0] * 9,
            "success": True,
            "source": "policy",
        }
        for i in range(count)
    ]


def _ready(memory: MemoryClient) -> bool:
    try:
        return memory.readyz().ready
    except ExpresError:
        return False


def disk_full(root: Path, settings: FaultSettings) -> FaultResult:
    result = FaultResult(
        "disk_full", f"the memory service's data directory full ({settings.disk_mb} MB tmpfs)"
    )
    disk = root / "disk"
    disk.mkdir(parents=True, exist_ok=True)
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={settings.disk_mb}m", "tmpfs", str(disk)],
        capture_output=True,
        text=True,
    )
    if mounted.returncode != 0:
        result.skipped = (
            f"cannot mount a tmpfs here ({mounted.stderr.strip() or mounted.returncode}); needs root"
        )
        return result
    dim = 64
    rng = np.random.default_rng(0)
    acknowledged: dict[str, int] = {}
    try:
        with _stack(root, settings, EXPRES_DATA_DIR=str(disk), EXPRES_EMBEDDING_DIM=str(dim)) as stack:
            stack.memory.start(wait_for="/readyz")
            with MemoryClient(stack.memory.url, timeout=30.0, retries=0) as memory:
                for i in range(5):
                    memory.insert_experiences(_experiences(f"before-{i}", 20, dim, rng))
                    acknowledged[f"before-{i}"] = 20
                free = shutil.disk_usage(disk).free
                filler = disk / "filler.bin"
                with open(filler, "wb") as out:  # leave ~256 KB: a few inserts fit, then the disk is full
                    out.truncate(0)
                    out.write(b"\0" * max(0, free - 256 * 1024))
                refusal: ExpresError | None = None
                sent = 0
                for i in range(400):
                    sent += 1
                    try:
                        memory.insert_experiences(_experiences(f"during-{i}", 50, dim, rng))
                        acknowledged[f"during-{i}"] = 50
                    except ExpresError as exc:
                        refusal = exc
                        break
                status = getattr(refusal, "status_code", None)
                ready = _ready(memory) if refusal is not None else None
                counts = count_by_episode(memory)
                intact = all(
                    counts.get(e) == n for e, n in acknowledged.items()
                )  # what was acknowledged so far
                half_stored = [e for e in counts if e not in acknowledged]  # a refused insert left rows
                filler.unlink()
                freed = time.monotonic()
                recovered = None
                for _ in range(50):
                    sent += 1
                    try:
                        memory.insert_experiences(_experiences("after", 20, dim, rng))
                        acknowledged["after"] = 20
                        recovered = time.monotonic()
                        break
                    except ExpresError:
                        time.sleep(0.1)
            stack.memory.kill()
            stack.memory.restart(wait_for="/readyz")
            with MemoryClient(stack.memory.url, timeout=30.0) as memory:
                survived = count_by_episode(memory)
                verified = _ready(memory)
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)
    lost = [e for e, n in acknowledged.items() if survived.get(e) != n]
    result.requests = 5 + sent
    result.refused = 1 if refusal is not None else 0
    result.failed = len(lost) + (0 if status in (503, 507) else 1)
    result.recovery_s = recovered - freed if recovered is not None else None
    result.figures.update(
        status=status,
        message=getattr(refusal, "detail", None),
        ready_while_full=ready,
        acknowledged_episodes=len(acknowledged),
        lost=lost[:5],
        ready_after_crash=verified,
    )
    result.checks["a full disk answers 507 or 503"] = status in (503, 507)
    result.checks["the answer says the disk is full"] = "full" in str(getattr(refusal, "detail", "")).lower()
    result.checks["what was stored is intact"] = intact
    result.checks["a refused insert stored nothing"] = not half_stored
    result.checks["writes succeed once space returns"] = recovered is not None
    result.checks["nothing acknowledged lost across a crash"] = not lost
    return result


def sigterm_memory(root: Path, settings: FaultSettings) -> FaultResult:
    result = FaultResult("sigterm_memory", f"SIGTERM of the memory service, {settings.robots} writers")
    dim = 64
    acknowledged: dict[str, int] = {}
    unanswered: list[str] = []  # the connection broke after the insert went out: did it run?
    unexpected: list[str] = []
    counts = {"sent": 0, "refused": 0}
    lock = threading.Lock()
    stop = threading.Event()
    ack_times: list[float] = []
    with _stack(root, settings, EXPRES_EMBEDDING_DIM=str(dim)) as stack:
        stack.memory.start(wait_for="/readyz")

        def writer(index: int) -> None:
            rng = np.random.default_rng(index)
            with MemoryClient(stack.memory.url, timeout=15.0, retries=0) as memory:
                batch = 0
                while not stop.is_set():
                    episode = f"writer{index}-{batch}"
                    batch += 1
                    with lock:
                        counts["sent"] += 1
                    try:
                        memory.insert_experiences(_experiences(episode, 10, dim, rng), new_episodes=True)
                        with lock:
                            acknowledged[episode] = 10
                            ack_times.append(time.monotonic())
                    except TransportError as exc:
                        with lock:
                            if cut_mid_request(exc):
                                unanswered.append(episode)
                            counts["refused"] += 1
                        time.sleep(0.2)
                    except ServiceUnavailable:
                        with lock:
                            counts["refused"] += 1
                        time.sleep(0.2)
                    except ExpresError as exc:
                        with lock:
                            unexpected.append(f"{episode}: {exc}")

        threads = [threading.Thread(target=writer, args=(i,), daemon=True) for i in range(settings.robots)]
        for thread in threads:
            thread.start()
        time.sleep(settings.warm_s)
        terminated = time.monotonic()
        stack.memory.stop()
        shutdown_s = time.monotonic() - terminated
        time.sleep(max(0.0, settings.down_s - shutdown_s))
        stack.memory.restart(wait_for="/readyz")
        back = time.monotonic()
        time.sleep(settings.after_s)
        stop.set()
        for thread in threads:
            thread.join(timeout=60)
        with MemoryClient(stack.memory.url, timeout=30.0) as memory:
            stored = count_by_episode(memory)
    lost = [e for e, n in acknowledged.items() if stored.get(e) != n]
    cut_after_running = [e for e in unanswered if e in stored]  # stored, but its answer never came
    result.requests = counts["sent"]
    result.refused = counts["refused"]
    result.failed = len(cut_after_running) + len(unexpected) + len(lost)
    result.recovery_s = _first_after(sorted(ack_times), back)
    result.figures.update(
        acknowledged=len(acknowledged),
        connections_cut=len(unanswered),
        cut_after_running=cut_after_running[:5],
        shutdown_s=shutdown_s,
        lost=lost[:5],
        examples=unexpected[:3],
    )
    result.checks["in-flight requests answered"] = not cut_after_running
    result.checks["nothing acknowledged lost"] = not lost
    result.checks["no unexpected error"] = not unexpected
    return result


def sigterm_inference(root: Path, settings: FaultSettings) -> FaultResult:
    result = FaultResult("sigterm_inference", f"SIGTERM of the inference service, {settings.robots} robots")
    with _stack(root, settings) as stack:
        services = _start(stack, "inference")
        inference = services["inference"]

        def shutdown() -> None:
            terminated = time.monotonic()
            inference.stop()
            result.figures["shutdown_s"] = time.monotonic() - terminated
            inference.restart(wait_for="/readyz")

        tally, stored, back, _ = _under_robots(stack, inference.url, settings, shutdown)
    _robot_result(result, tally, stored)
    result.recovery_s = _first_after(tally.ack_times, back)
    result.checks["acts answered again after the restart"] = result.recovery_s is not None
    # An outcome stored while its answer was lost (the retry got 409) is an in-flight request cut short.
    result.checks["in-flight outcome reports answered"] = not tally.stored_earlier
    return result


SCENARIOS: dict[str, Callable[[Path, FaultSettings], FaultResult]] = {
    "memory_kill": memory_kill,
    "trainer_kill": trainer_kill,
    "adapter_swaps": adapter_swaps,
    "disk_full": disk_full,
    "sigterm_memory": sigterm_memory,
    "sigterm_inference": sigterm_inference,
    "sigterm_trainer": sigterm_trainer,
}


def run_scenarios(names: list[str], settings: FaultSettings, root: Path | None = None) -> list[FaultResult]:
    results = []
    with tempfile.TemporaryDirectory(prefix="expres-bench-faults-") as scratch:
        base = root or Path(scratch)
        for name in names:
            results.append(SCENARIOS[name](base / name, settings))
    return results


def format_results(results: list[FaultResult]) -> str:
    lines = [
        "| scenario | fault | requests | failed | refused, retried | recovery | invariants |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in results:
        if r.skipped:
            lines.append(f"| {r.scenario} | {r.fault} | - | - | - | - | skipped: {r.skipped} |")
            continue
        recovery = "-" if r.recovery_s is None else f"{r.recovery_s:.2f} s"
        broken = [name for name, ok in r.checks.items() if not ok]
        verdict = f"all {len(r.checks)} held" if not broken else "BROKEN: " + "; ".join(broken)
        lines.append(
            f"| {r.scenario} | {r.fault} | {r.requests} | {r.failed} | {r.refused} | {recovery} | {verdict} |"
        )
    return "\n".join(lines)


def run_benchmark(args: argparse.Namespace) -> int:
    names = args.scenarios  # checked by the parser (expres.services.benchmarks.cli)
    settings = FaultSettings(
        checkpoint=Path(args.checkpoint) if args.checkpoint else None,
        robots=args.robots,
        swaps=args.swaps,
        job_overrides={},
    )
    results = run_scenarios(names, settings)
    if args.json:
        print(json.dumps([{**asdict(r), "passed": r.passed} for r in results], indent=2, default=str))
    else:
        print(format_results(results))
        for r in results:
            shown = {k: v for k, v in r.figures.items() if k != "examples" or v}
            print(f"{r.scenario}: {json.dumps(shown, default=str)}")
    return 0 if all(r.passed or r.skipped for r in results) else 1
