"""`expres bench inference`: `/v1/act` over loopback against the in-process forward pass, same inputs,
same run. Figures: in-process and HTTP latency (1 client, p50/p99, measured in alternation) and their ratio,
and the request rate of 1 client against 8 concurrent clients (the gain of batching). With `--sites N`
(default 4), after those runs, once every site serves its own adapter: the same 8 clients spread over N
sites (rows of several adapters in each batch) against the 8 on one adapter; and what routing costs an
episode's first query (the memory's vote over 1,000 stored experiences) against one that names its site;
and what steering by stored successes adds to a query (the frame embedded first, the memory's 5 nearest
successes of the command, the prior over the bins) against the same query unsteered.

The 1-client HTTP latency is measured twice, through httpx (what the SDK sends with) and through the
standard library's `http.client` on a kept-alive connection: the second is the server's overhead (the
target's ratio), the first adds what the client library costs. A third arm on the same connection,
`GET /v1/policy` (authenticated, no body, no model), is the floor: what any request to this server
costs, whatever it asks; beside it, a no-op app under the same uvicorn (`NoopServer`) is the server
stack's own floor, before FastAPI or the service does anything. A fourth sends the same queries over the act stream (`WS /v1/act/stream`, one
websocket, the frame as bytes): what the act overhead is without a request per query. Its 8-client
rate against its 1-client rate is the stream's batching gain.

The memory and inference services run as child processes; request bodies are encoded before the
clock starts, so the figures are the service's, not the benchmark client's PNG encoder.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import itertools
import json
import operator
import random
import statistics
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from expres.clients.supervisor import LocalStack
from expres.services.benchmarks.http import JSON, KeepAliveClient, NoopServer
from expres.services.inference.config import InferenceSettings
from expres.services.inference.images import encode_png, resize
from expres.services.policy.protocol import AdaptablePolicy, Policy

INSTRUCTION = "put the red cube in the bowl"
FRAMES = 16
SERVING_SIZE = 224  # the service's EXPRES_IMAGE_SIZE default: the in-process path resizes the same way


def _frames(size: int) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, size=(size, size, 3), dtype=np.uint8) for _ in range(FRAMES)]


def _body(
    frame: np.ndarray,
    encoding: str,
    site: str | None = None,
    episode_id: str | None = None,
    steer: bool | None = None,
) -> bytes:
    if encoding == "raw":
        image: Any = {
            "format": "raw",
            "data": base64.b64encode(frame.tobytes()).decode(),
            "shape": list(frame.shape),
        }
    else:
        image = base64.b64encode(encode_png(frame)).decode()
    body: dict[str, Any] = {"instruction": INSTRUCTION, "image": image}
    if site is not None:
        body["site"] = site
    if episode_id is not None:
        body.update(episode_id=episode_id, record=False)
    if steer is not None:
        body["steer"] = steer
    return json.dumps(body).encode()


def _percentiles(samples: list[float]) -> dict[str, float]:
    ordered = np.asarray(samples) * 1000
    return {
        "p50_ms": float(np.percentile(ordered, 50)),
        "p99_ms": float(np.percentile(ordered, 99)),
        "mean_ms": float(ordered.mean()),
    }


def one_client(
    policy: Policy,
    url: str,
    frames: list[np.ndarray],
    bodies: list[bytes],
    messages: list[bytes],
    requests: int,
    noop_url: str,
) -> tuple[dict[str, float], dict[str, float], dict[str, float], dict[str, float]]:
    """In-process forward pass, an httpx client, an `http.client` connection and the floor on it, request
    by request in rotation, so that all see the same machine (other load on a shared 2-core box hits them
    alike). Each request runs the arms in another of their permutations: no arm always runs right after another
    (the server just warm from the previous request, or the in-process model just evicted by it).
    Returns (in-process, httpx, http.client, stream) figures; the http.client ones hold the floor's,
    `GET /v1/policy` on the same connection, as `floor_p50_ms`, and the no-op app's at `noop_url` as
    `noop_floor_p50_ms`."""
    samples: dict[str, list[float]] = {
        "local": [],
        "httpx": [],
        "stdlib": [],
        "floor": [],
        "noop": [],
        "stream": [],
    }
    answers: list[bytes] = []  # the http.client arm's replies, read after the clock for their timings
    replies: list[str | bytes] = []  # the stream's, likewise
    with (
        httpx.Client(base_url=url, timeout=60) as client,
        KeepAliveClient(url) as plain,
        KeepAliveClient(noop_url) as noop,
        _open_stream(url) as stream,
    ):

        def local(frame: np.ndarray, _: bytes) -> None:
            pixels = resize(frame, SERVING_SIZE)[None]
            policy.act_from_embedding(policy.embed(pixels), [INSTRUCTION], None)

        def through_httpx(_: np.ndarray, body: bytes) -> None:
            client.post("/v1/act", content=body, headers=JSON).raise_for_status()

        def through_stdlib(_: np.ndarray, body: bytes) -> None:
            answers.append(plain.post("/v1/act", body))

        def floor(_: np.ndarray, __: bytes) -> None:
            plain.get("/v1/policy")

        def noop_floor(_: np.ndarray, __: bytes) -> None:
            noop.get("/")

        def through_stream(_: np.ndarray, message: bytes) -> None:
            stream.send(message)
            replies.append(stream.recv())

        arms = {
            "local": local,
            "httpx": through_httpx,
            "stdlib": through_stdlib,
            "floor": floor,
            "noop": noop_floor,
            "stream": through_stream,
        }
        # Shuffled once (seeded): any number of requests then draws its orders evenly, where the
        # permutations in itertools' order would start most of a short run with the same arms.
        orders = list(itertools.permutations(arms))
        random.Random(0).shuffle(orders)
        for index in range(requests + 10):
            frame = frames[index % len(frames)]
            for name in orders[index % len(orders)]:
                payload = messages[index % len(messages)] if name == "stream" else bodies[index % len(bodies)]
                started = time.perf_counter()
                arms[name](frame, payload)
                if index >= 10:  # warm-up excluded
                    samples[name].append(time.perf_counter() - started)
    figures = {name: _percentiles(values) for name, values in samples.items()}
    for name in ("httpx", "stdlib", "stream"):
        figures[name]["requests_per_s"] = len(samples[name]) / sum(samples[name])
    figures["stdlib"].update(_where_the_time_goes(samples["stdlib"], answers[-len(samples["stdlib"]) :]))
    figures["stdlib"]["floor_p50_ms"] = figures["floor"]["p50_ms"]
    figures["stdlib"]["noop_floor_p50_ms"] = figures["noop"]["p50_ms"]
    stream_timings = [json.loads(reply)["response"] for reply in replies[-len(samples["stream"]) :]]
    figures["stream"].update(_where_the_time_goes(samples["stream"], stream_timings))
    return figures["local"], figures["httpx"], figures["stdlib"], figures["stream"]


def _open_stream(url: str) -> Any:
    """A raw websocket to the act stream (no SDK around it, as `KeepAliveClient` is for HTTP)."""
    from websockets.sync.client import connect

    from expres.clients.sdk.act_stream import stream_url

    return connect(stream_url(url), compression=None, max_size=None, open_timeout=60)


def _messages(frames: list[np.ndarray], encoding: str) -> list[bytes]:
    """The stream's messages of the same queries as `_body`'s: raw pixels or the same PNG file."""
    from expres.clients.sdk.act_stream import encode_query

    if encoding == "raw":
        return [encode_query(INSTRUCTION, frame) for frame in frames]
    return [encode_query(INSTRUCTION, encode_png(frame)) for frame in frames]


def _where_the_time_goes(round_trips_s: list[float], answers: list[Any]) -> dict[str, float]:
    """Medians, per request, of the parts of a round trip the reply's `timing` separates: the forward
    pass (`infer_ms`), the service's own work around it (`total_ms` - `infer_ms`: decoding, the hand-over
    to the batcher and back, the reply), and everything outside the service's handler (round trip -
    `total_ms`: the client, the loopback, uvicorn, routing, auth, body parsing and validation, the
    response's bytes)."""
    timings = [(json.loads(a) if isinstance(a, bytes) else a)["timing"] for a in answers]
    return {
        "forward_p50_ms": float(np.median([t["infer_ms"] for t in timings])),
        "in_service_p50_ms": float(np.median([t["total_ms"] - t["infer_ms"] for t in timings])),
        "outside_service_p50_ms": float(
            np.median([rt * 1000 - t["total_ms"] for rt, t in zip(round_trips_s, timings, strict=True)])
        ),
    }


def many_clients(
    url: str, bodies: list[bytes], clients: int, seconds: float, per_client: list[list[bytes]] | None = None
) -> dict[str, float]:
    """`clients` threads posting for `seconds`; `per_client[i]`, when given, are client i's bodies."""

    def posting(offset: int) -> Iterator[Callable[[int], tuple[int | None, str]]]:
        mine = bodies if per_client is None else per_client[offset]
        with httpx.Client(base_url=url, timeout=60) as client:

            def post(index: int) -> tuple[int | None, str]:
                answer = client.post("/v1/act", content=mine[index % len(mine)], headers=JSON)
                if answer.status_code != 200:
                    return None, answer.text[:200]
                return answer.json()["batch_size"], ""

            yield post

    return _concurrently(posting, clients, seconds)


def many_streams(url: str, messages: list[bytes], clients: int, seconds: float) -> dict[str, float]:
    """`clients` threads, each on its own act stream, sending for `seconds`."""

    def streaming(_: int) -> Iterator[Callable[[int], tuple[int | None, str]]]:
        with _open_stream(url) as stream:

            def send(index: int) -> tuple[int | None, str]:
                stream.send(messages[index % len(messages)])
                reply = json.loads(stream.recv())
                if reply["status"] != 200:
                    return None, str(reply.get("error"))[:200]
                return reply["response"]["batch_size"], ""

            yield send

    return _concurrently(streaming, clients, seconds)


def _concurrently(
    open_client: Callable[[int], Iterator[Callable[[int], tuple[int | None, str]]]],
    clients: int,
    seconds: float,
) -> dict[str, float]:
    """`clients` threads, each with its own connection (`open_client(i)` yields its query function:
    index -> (batch size, "") or (None, the error)), querying from one start for `seconds`."""
    done: list[int] = []
    batch_sizes: list[int] = []
    errors: list[str] = []
    start_gate = threading.Barrier(clients + 1)
    stop_at = [0.0]

    def run(offset: int) -> None:
        count = 0
        with contextlib.contextmanager(open_client)(offset) as query:
            start_gate.wait()
            index = offset
            while time.perf_counter() < stop_at[0]:
                batch_size, error = query(index)
                if batch_size is None:
                    errors.append(error)
                else:
                    batch_sizes.append(batch_size)
                    count += 1
                index += 1
        done.append(count)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(clients)]
    for thread in threads:
        thread.start()
    stop_at[0] = time.perf_counter() + seconds
    started = time.perf_counter()
    start_gate.wait()
    for thread in threads:
        thread.join()
    elapsed = time.perf_counter() - started
    return {
        "requests_per_s": sum(done) / elapsed,
        "mean_batch_size": statistics.fmean(batch_sizes) if batch_sizes else 0.0,
        "errors": float(len(errors)),
    }


TARGETS = {
    "http_over_in_process_p50": ("<=", 1.2),
    "stream_over_in_process_p50": ("<=", 1.2),
    "throughput_gain": (">=", 2.0),
    "stream_throughput_gain": (">=", 2.0),
    "mixed_over_one_adapter": (">=", 0.8),
    "routing_added_p50_ms": ("<=", 1.0),
}
_MEETS = {"<=": operator.le, ">=": operator.ge}


def _target(name: str) -> str:
    sense, bound = TARGETS[name]
    return f"{sense} {bound}"


def measure(
    policy: Policy,
    url: str,
    frames: list[np.ndarray],
    bodies: list[bytes],
    messages: list[bytes],
    args: argparse.Namespace,
    noop_url: str,
) -> dict[str, Any]:
    """One run: the 1-client rotation, then the concurrent clients' windows, HTTP then the stream (no
    adapter serves yet)."""
    local, http_one, stdlib_one, stream_one = one_client(
        policy, url, frames, bodies, messages, args.requests, noop_url
    )
    http_many = many_clients(url, bodies, args.clients, args.seconds)
    stream_many = many_streams(url, messages, args.clients, args.seconds)
    return {
        "in_process": local,
        "http_1_client": stdlib_one,
        "http_1_client_httpx": http_one,
        "stream_1_client": stream_one,
        f"http_{args.clients}_clients": http_many,
        f"stream_{args.clients}_clients": stream_many,
        "http_over_in_process_p50": stdlib_one["p50_ms"] / local["p50_ms"],
        "httpx_over_in_process_p50": http_one["p50_ms"] / local["p50_ms"],
        "stream_over_in_process_p50": stream_one["p50_ms"] / local["p50_ms"],
        "throughput_gain": http_many["requests_per_s"] / http_one["requests_per_s"],
        "stream_throughput_gain": stream_many["requests_per_s"] / stream_one["requests_per_s"],
    }


def measure_sites(url: str, frames: list[np.ndarray], args: argparse.Namespace) -> dict[str, Any]:
    """One run of the sites' arms, once every site has its adapter: the clients on one adapter against
    the clients spread over the sites, and what routing adds to an episode's first query."""
    sites: dict[str, Any] = {}
    if args.sites:
        frames_of = [frames[i % len(frames)] for i in range(len(frames))]
        one = [[_body(f, args.encoding, site=_site(0)) for f in frames_of] for _ in range(args.clients)]
        mixed = [
            [_body(f, args.encoding, site=_site(client % args.sites)) for f in frames_of]
            for client in range(args.clients)
        ]
        one_adapter = many_clients(url, [], args.clients, args.seconds, per_client=one)
        mixed_adapters = many_clients(url, [], args.clients, args.seconds, per_client=mixed)
        routed, explicit = routing_cost(url, frames, args)
        steered, unsteered = steering_cost(url, frames, args)
        sites = {
            f"http_{args.clients}_clients_one_adapter": one_adapter,
            f"http_{args.clients}_clients_{args.sites}_sites": mixed_adapters,
            "mixed_over_one_adapter": mixed_adapters["requests_per_s"] / one_adapter["requests_per_s"],
            "first_query_routed": routed,
            "first_query_explicit": explicit,
            "routing_added_p50_ms": routed["p50_ms"] - explicit["p50_ms"],
            "query_steered": steered,
            "query_unsteered": unsteered,
            "steering_added_p50_ms": steered["p50_ms"] - unsteered["p50_ms"],
        }
    return sites


def _site(index: int) -> str:
    return f"site-{index}"


def _alternating(
    url: str,
    frames: list[np.ndarray],
    args: argparse.Namespace,
    bodies: dict[str, Callable[[np.ndarray, int], bytes]],
) -> tuple[dict[str, float], dict[str, float]]:
    """Two arms of 1-client queries in alternation (which goes first turns every request), each arm's
    body made per request by `bodies[arm](frame, index)`; 10 warm-up rounds are not counted."""
    first, second = bodies
    samples: dict[str, list[float]] = {first: [], second: []}
    with KeepAliveClient(url) as plain:
        for index in range(args.requests + 10):
            frame = frames[index % len(frames)]
            for arm in (first, second) if index % 2 == 0 else (second, first):
                body = bodies[arm](frame, index)
                started = time.perf_counter()
                plain.post("/v1/act", body)
                if index >= 10:
                    samples[arm].append(time.perf_counter() - started)
    return _percentiles(samples[first]), _percentiles(samples[second])


def routing_cost(
    url: str, frames: list[np.ndarray], args: argparse.Namespace
) -> tuple[dict[str, float], dict[str, float]]:
    """The first query of new episodes: routed by the memory (no site) against naming its site. Each
    is an episode's first query (`record: false`: nothing stored)."""
    return _alternating(
        url,
        frames,
        args,
        {
            "routed": lambda frame, i: _body(frame, args.encoding, episode_id=f"bench-routed-{i}"),
            "explicit": lambda frame, i: _body(
                frame, args.encoding, site=_site(i % args.sites), episode_id=f"bench-explicit-{i}"
            ),
        },
    )


def steering_cost(
    url: str, frames: list[np.ndarray], args: argparse.Namespace
) -> tuple[dict[str, float], dict[str, float]]:
    """Later queries of two running episodes at site 0: one steered by its 5 stored successes (every
    frame has them, see `prepare_sites`), one asking for no steering."""

    def body(steer: bool) -> Callable[[np.ndarray, int], bytes]:
        episode = f"bench-{'steered' if steer else 'unsteered'}"
        return lambda frame, _: _body(frame, args.encoding, site=_site(0), episode_id=episode, steer=steer)

    return _alternating(url, frames, args, {"steered": body(True), "unsteered": body(False)})


def prepare_sites(
    policy: AdaptablePolicy,
    memory_url: str,
    inference_url: str,
    sites: int,
    root: Path,
    frames: list[np.ndarray],
) -> None:
    """One random adapter per site, activated; 1,000 stored experiences over the sites (what the
    routing vote searches), their embeddings clustered per site; and 5 successes of site 0 at each
    benchmark frame (what steering finds)."""
    from expres.clients.sdk import ExpresClient, MemoryClient
    from expres.services.policy.adaptation import write_random_adapter

    rng = np.random.default_rng(0)
    with MemoryClient(memory_url, timeout=120) as memory, ExpresClient(inference_url, timeout=120) as api:
        for index in range(sites):
            directory = write_random_adapter(policy, root / f"adapter-{index}", index, ["q_proj", "v_proj"])
            metadata = {
                "base_checkpoint_id": policy.checkpoint_id,
                "encoder_id": policy.encoder_id,
                "site": _site(index),
                "metrics": {"gate": {"passed": True}, "activate": False},
            }
            api.activate_adapter(memory.upload_adapter(directory, metadata).id)
        tokens = policy.tokenize(INSTRUCTION)
        centres = rng.normal(size=(sites, policy.embed_dim))
        items = []
        for i in range(1000):
            vector = centres[i % sites] + 0.3 * rng.normal(size=policy.embed_dim)
            items.append(
                {
                    "embedding": (vector / np.linalg.norm(vector)).tolist(),
                    "encoder_id": policy.encoder_id,
                    "instruction": INSTRUCTION,
                    "instruction_tokens": tokens,
                    "task": "bench",
                    "domain": _site(i % sites),
                    "episode_id": f"bench-memory-{i}",
                    "step_index": 0,
                    "action_chunk": np.zeros((policy.chunk_size, 7)).tolist(),
                    "success": i % 3 != 0,
                    "source": "demonstration",
                }
            )
        served = np.stack([resize(frame, SERVING_SIZE) for frame in frames])
        for f, embedding in enumerate(policy.embed(served)):
            for copy in range(5):
                items.append(
                    {
                        **items[0],
                        "embedding": embedding.tolist(),
                        "domain": _site(0),
                        "episode_id": f"bench-success-{f}-{copy}",
                        "action_chunk": rng.uniform(-0.02, 0.02, (policy.chunk_size, 7)).tolist(),
                        "success": True,
                    }
                )
        for start in range(0, len(items), 200):
            memory.insert_experiences(items[start : start + 200])


def summarise(runs: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Median, range and the number of runs that meet it, for each target's figure."""
    summary = {}
    for name, (sense, bound) in TARGETS.items():
        values = [run[name] for run in runs if name in run]
        if not values:
            continue
        summary[name] = {
            "median": float(np.median(values)),
            "min": min(values),
            "max": max(values),
            "runs_meeting_target": sum(_MEETS[sense](value, bound) for value in values),
        }
    return summary


def run_benchmark(args: argparse.Namespace) -> int:
    from expres.services.policy.embedded import load_policy

    if args.runs < 1:
        raise SystemExit("--runs: expected at least 1")
    frames = _frames(args.image_size)
    bodies = [_body(frame, args.encoding) for frame in frames]
    messages = _messages(frames, args.encoding)
    import torch

    torch.set_num_threads(args.threads)  # the in-process baseline runs as the service does
    # The plain arms compare the same computation in and out of process: no steering there (its own
    # arm asks for it per request and is measured against the same query unsteered).
    env = {"EXPRES_TORCH_THREADS": str(args.threads), "EXPRES_STEERING": "off"}
    if args.workers is not None:
        env["EXPRES_BATCH_WORKERS"] = str(args.workers)
    if args.checkpoint:
        env["EXPRES_CHECKPOINT"] = args.checkpoint
    policy = load_policy(args.checkpoint)
    with (
        tempfile.TemporaryDirectory(prefix="expres-bench-inference-") as root,
        LocalStack(Path(root), env) as stack,
        NoopServer(log_path=Path(root) / "logs" / "noop.log") as noop,
    ):
        stack.memory.start(wait_for="/readyz")
        inference = stack.service("inference").start(wait_for="/readyz")
        runs = [
            measure(policy, inference.url, frames, bodies, messages, args, noop.url) for _ in range(args.runs)
        ]
        if args.sites:
            # Once every site serves its adapter (and requests naming no site are routed), in their own runs.
            prepare_sites(policy, stack.memory.url, inference.url, args.sites, Path(root), frames)
            for run in runs:
                run.update(measure_sites(inference.url, frames, args))
    figures = {
        "image": f"{args.image_size}x{args.image_size} {args.encoding}",
        "torch_threads": args.threads,
        "batch_workers": args.workers or InferenceSettings.model_fields["batch_workers"].default,
        "runs": runs,
        "summary": summarise(runs),
        "targets": {name: _target(name) for name in TARGETS if name in runs[0]},
    }
    if args.json:
        print(json.dumps(figures, indent=2))
        return 0
    print(
        f"/v1/act, {figures['image']} frames, {args.requests} requests, {args.clients} clients for "
        f"{args.seconds:g} s, {args.threads} torch thread(s), {figures['batch_workers']} batch worker(s), "
        f"{args.runs} run(s)"
    )
    for index, run in enumerate(runs):
        if args.runs > 1:
            print(f"run {index + 1}")
        _print_run(run, args.clients)
    if args.runs > 1:
        for name, row in figures["summary"].items():
            print(
                f"{name} over {args.runs} runs: median {row['median']:.2f}, {row['min']:.2f}-{row['max']:.2f}, "
                f"{row['runs_meeting_target']} of {args.runs} meet the target ({_target(name)})"
            )
    return 0


def _print_run(run: dict[str, Any], clients: int) -> None:
    local, stdlib_one, http_one = run["in_process"], run["http_1_client"], run["http_1_client_httpx"]
    stream_one = run["stream_1_client"]
    http_many, stream_many = run[f"http_{clients}_clients"], run[f"stream_{clients}_clients"]
    print(f"{'':24s}{'p50 ms':>10s}{'p99 ms':>10s}{'req/s':>10s}")
    print(
        f"{'in-process forward':24s}{local['p50_ms']:10.2f}{local['p99_ms']:10.2f}{1000 / local['mean_ms']:10.1f}"
    )
    for label, row in (
        ("HTTP, 1 client", stdlib_one),
        ("  same, through httpx", http_one),
        ("act stream, 1 client", stream_one),
    ):
        print(f"{label:24s}{row['p50_ms']:10.2f}{row['p99_ms']:10.2f}{row['requests_per_s']:10.1f}")
    for label, many in (
        (f"HTTP, {clients} clients", http_many),
        (f"act stream, {clients} clients", stream_many),
    ):
        print(
            f"{label:24s}{'':10s}{'':10s}{many['requests_per_s']:10.1f}"
            f"   (mean batch {many['mean_batch_size']:.2f}, errors {int(many['errors'])})"
        )
    print(
        f"of a 1-client HTTP request (p50 per part): forward {stdlib_one['forward_p50_ms']:.2f} ms, in the "
        f"service around it {stdlib_one['in_service_p50_ms']:.2f} ms, outside the service's handler "
        f"{stdlib_one['outside_service_p50_ms']:.2f} ms; the floor of any request (GET /v1/policy, same "
        f"connection) {stdlib_one['floor_p50_ms']:.2f} ms, of a no-op app under the same uvicorn "
        f"{stdlib_one['noop_floor_p50_ms']:.2f} ms"
    )
    print(
        f"of an act-stream query: forward {stream_one['forward_p50_ms']:.2f} ms, in the service around it "
        f"{stream_one['in_service_p50_ms']:.2f} ms, outside it {stream_one['outside_service_p50_ms']:.2f} ms"
    )
    print(
        f"HTTP p50 / in-process p50 = {run['http_over_in_process_p50']:.2f} "
        f"(target {_target('http_over_in_process_p50')}; "
        f"through httpx {run['httpx_over_in_process_p50']:.2f}); act stream p50 / in-process p50 = "
        f"{run['stream_over_in_process_p50']:.2f} (target {_target('stream_over_in_process_p50')})"
    )
    print(
        f"{clients}-client / 1-client rate = {run['throughput_gain']:.2f} over HTTP, "
        f"{run['stream_throughput_gain']:.2f} over the act stream (target {_target('throughput_gain')})"
    )
    if "mixed_over_one_adapter" in run:
        one = next(v for k, v in run.items() if k.endswith("_one_adapter"))
        mixed = next(v for k, v in run.items() if k.endswith("_sites") and isinstance(v, dict))
        print(
            f"{clients} clients on one adapter {one['requests_per_s']:.1f} req/s (mean batch "
            f"{one['mean_batch_size']:.2f}), over the sites {mixed['requests_per_s']:.1f} req/s (mean batch "
            f"{mixed['mean_batch_size']:.2f}): {run['mixed_over_one_adapter']:.2f} "
            f"(target {_target('mixed_over_one_adapter')})"
        )
        routed, explicit = run["first_query_routed"], run["first_query_explicit"]
        print(
            f"episode's first query p50: routed {routed['p50_ms']:.2f} ms, site named {explicit['p50_ms']:.2f} ms: "
            f"routing adds {run['routing_added_p50_ms']:.2f} ms (target {_target('routing_added_p50_ms')})"
        )
        steered, unsteered = run["query_steered"], run["query_unsteered"]
        print(
            f"later query p50: steered by 5 stored successes {steered['p50_ms']:.2f} ms, unsteered "
            f"{unsteered['p50_ms']:.2f} ms: steering adds {run['steering_added_p50_ms']:.2f} ms"
        )
