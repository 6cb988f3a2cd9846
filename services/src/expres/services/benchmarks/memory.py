"""`expres bench memory`: insert throughput, retrieve latency (in-process, HTTP, numpy, FAISS flat), the
quantised indexes (sq8, binary) beside exact, and the IVF index's latency and recall@5 against exact search, all on the same data in one run.

HTTP is timed with the standard library's client on a kept-alive connection (the service's own
overhead, `expres.services.benchmarks.http`) and, in rotation with it, through httpx, the SDK's client."""

from __future__ import annotations

import argparse
import functools
import json
import os
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from expres.clients.supervisor import ServiceProcess
from expres.schemas.memory import BufferName, ExperienceIn
from expres.services.benchmarks.http import JSON, KeepAliveClient, NoopServer
from expres.services.memory.config import MemorySettings
from expres.services.memory.index import IvfIndex, RowFilter, RowMeta
from expres.services.memory.store import ExperienceStore

ENCODER = "bench-encoder"
K = 5
_ACTIONS: list[list[float]] = [[0.0] * 7 for _ in range(8)]


def _percentiles(samples_s: list[float]) -> dict[str, float]:
    values = np.asarray(samples_s) * 1000
    return {"p50_ms": float(np.percentile(values, 50)), "p99_ms": float(np.percentile(values, 99))}


def _time(call: Callable[[], Any], repeats: int) -> dict[str, float]:
    call()  # warm-up
    samples = []
    for _ in range(repeats):
        started = time.perf_counter()
        call()
        samples.append(time.perf_counter() - started)
    return _percentiles(samples)


def _time_in_rotation(
    calls: Sequence[Callable[[], Any]], repeats: int, block: int = 1
) -> list[dict[str, float]]:
    """The calls timed in rotation, so that other load on the machine hits them alike: `block` calls
    of one, then `block` of the next. With `block` > 1 the first call of each block is not timed: two
    stores of 82 MB each evict each other from the cache, which a deployment (one store) never sees, so
    a block times each warm, as it serves."""
    for call in calls:  # warm-up
        call()
    samples: list[list[float]] = [[] for _ in calls]
    rounds = -(-repeats // block)
    for _ in range(rounds):
        for call, into in zip(calls, samples, strict=True):
            if block > 1:
                call()  # refills the cache the other store's block emptied
            for _ in range(block):
                started = time.perf_counter()
                call()
                into.append(time.perf_counter() - started)
    return [_percentiles(values) for values in samples]


def _unit(rng: np.random.Generator, n: int, dim: int) -> np.ndarray:
    vectors = rng.standard_normal((n, dim), dtype=np.float32)
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    return vectors


def _items(vectors: np.ndarray, success: bool, offset: int) -> list[ExperienceIn]:
    # model_construct: the benchmark feeds valid data and measures the store, not pydantic.
    return [
        ExperienceIn.model_construct(
            embedding=vector,
            encoder_id=ENCODER,
            instruction="pick up the can",
            instruction_tokens=[1, 2, 3],
            task="can",
            domain="target",
            episode_id=f"ep{(offset + i) // 50}",
            step_index=(offset + i) % 50,
            action_chunk=_ACTIONS,
            state=None,
            success=success,
            source="policy",
        )
        for i, vector in enumerate(vectors)
    ]


def bench_insert(dim: int, count: int, rng: np.random.Generator) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as directory:
        settings = MemorySettings(
            data_dir=Path(directory),
            embedding_dim=dim,
            success_capacity=count,
            failure_capacity=count,
            sqlite_synchronous="FULL",
        )
        store = ExperienceStore.open(settings)
        vectors = _unit(rng, count, dim)
        started = time.perf_counter()
        for start in range(0, count, 64):
            store.insert(_items(vectors[start : start + 64], bool(start % 128), start))
        elapsed = time.perf_counter() - started
        store.close()
    return {"experiences": count, "batch": 64, "synchronous": "FULL", "experiences_per_s": count / elapsed}


def _memory_child(settings: MemorySettings) -> ServiceProcess:
    env = {
        "EXPRES_INDEX_KIND": settings.index_kind,
        "EXPRES_DATA_DIR": str(settings.data_dir),
        "EXPRES_EMBEDDING_DIM": str(settings.embedding_dim),
        "EXPRES_SUCCESS_CAPACITY": str(settings.success_capacity),
        "EXPRES_FAILURE_CAPACITY": str(settings.failure_capacity),
        "EXPRES_LOG_LEVEL": "WARNING",
        "EXPRES_API_KEY": "",  # auth off: the figure is the service's, not the token check's
    }
    return ServiceProcess("memory", env, log_path=Path(settings.data_dir) / "memory.log")


def bench_retrieve(dim: int, size: int, repeats: int, rng: np.random.Generator) -> dict[str, Any]:
    import faiss
    import httpx

    from expres.schemas.memory import RetrieveRequest
    from expres.services.memory.retrieval import retrieve

    with tempfile.TemporaryDirectory() as directory:
        settings = MemorySettings(
            data_dir=Path(directory),
            embedding_dim=dim,
            success_capacity=size,
            failure_capacity=size,
            sqlite_synchronous="NORMAL",
        )
        store = ExperienceStore.open(settings)
        matrices = {}
        for buffer, success in (("success", True), ("failure", False)):
            matrices[buffer] = _unit(rng, size, dim)
            for start in range(0, size, 2000):
                store.insert(_items(matrices[buffer][start : start + 2000], success, start))
        query = _unit(rng, 1, dim)
        row_filter = RowFilter()

        def in_process_search() -> None:
            for buffer in ("success", "failure"):
                store.search(buffer, query, K, row_filter)

        def numpy_brute_force() -> None:
            for matrix in matrices.values():
                scores = matrix @ query[0]
                top = np.argpartition(-scores, min(K, size - 1))[:K]
                top[np.argsort(-scores[top])]

        flats = []
        for matrix in matrices.values():
            flat = faiss.IndexFlatIP(dim)
            flat.add(matrix)
            flats.append(flat)

        def faiss_flat() -> None:
            for flat in flats:
                flat.search(query, K)

        request = RetrieveRequest(queries=query.tolist(), encoder_id=ENCODER, k=K)
        figures: dict[str, Any] = {
            "N_per_buffer": size,
            "in_process_search": _time(in_process_search, repeats),
            "in_process_retrieve": _time(lambda: retrieve(store, request), repeats),
            "numpy_brute_force": _time(numpy_brute_force, repeats),
            "faiss_index_flat_ip": _time(faiss_flat, repeats),
        }
        store.close()
        started = time.perf_counter()
        child = _memory_child(settings).start(wait_for="/readyz", timeout_s=600)
        try:
            with httpx.Client(base_url=child.url, timeout=30) as client:
                figures["service_start_s"] = time.perf_counter() - started
                # Encoded once, before the clock: the figure is the service's, not the client's JSON encoder.
                body = request.model_dump_json().encode()
                with KeepAliveClient(str(client.base_url)) as plain:
                    figures["http_retrieve"], figures["http_retrieve_httpx"] = _time_in_rotation(
                        [
                            lambda: plain.post("/v1/retrieve", body),
                            lambda: client.post(
                                "/v1/retrieve", content=body, headers=JSON
                            ).raise_for_status(),
                        ],
                        repeats,
                    )
        finally:
            child.stop(grace_s=30)
    search, brute = figures["in_process_search"]["p50_ms"], figures["numpy_brute_force"]["p50_ms"]
    figures["search_over_numpy"] = search / brute
    figures["http_over_in_process_search"] = figures["http_retrieve"]["p50_ms"] / search
    return figures


# Per-dimension noise around each cluster center. Two members of a cluster then have cosine ~0.81
# (1 / (1 + 1024 * 0.015^2)): looser than real frames of one episode (the experiment's exact top-5 mean
# similarity is 0.96), so the approximate index is not flattered. At 0.05 (cosine ~0.28: neighbours
# barely above chance) IVF at 10^6 measured recall@5 0.25; the figures print the regime they measured.
CLUSTER_NOISE = 0.015


def _clustered(dim: int, size: int, queries: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Clustered data (as frames of episodes are): 1 center per 100 vectors plus noise; queries near
    random centers. Both unit norm, float32."""
    centers = _unit(rng, max(size // 100, 1), dim)
    data = np.empty((size, dim), dtype=np.float32)
    for start in range(0, size, 50_000):
        stop = min(start + 50_000, size)
        noisy = centers[rng.integers(0, len(centers), stop - start)] + CLUSTER_NOISE * rng.standard_normal(
            (stop - start, dim), dtype=np.float32
        )
        data[start:stop] = noisy / np.linalg.norm(noisy, axis=1, keepdims=True)
    near = centers[rng.integers(0, len(centers), queries)] + CLUSTER_NOISE * rng.standard_normal(
        (queries, dim), dtype=np.float32
    )
    return data, near / np.linalg.norm(near, axis=1, keepdims=True)


def _top_k(data: np.ndarray, queries: np.ndarray) -> np.ndarray:
    return np.argpartition(-(queries @ data.T), K, axis=1)[:, :K]


def _mean_similarity(data: np.ndarray, queries: np.ndarray, ids: np.ndarray) -> float:
    return float(np.einsum("qd,qkd->qk", queries, data[ids]).mean())


def _recall(found: np.ndarray, exact: np.ndarray) -> float:
    hits = sum(len(set(f.tolist()) & set(e.tolist())) for f, e in zip(found, exact, strict=True))
    return hits / exact.size


def bench_float16(dim: int, size: int, repeats: int, rng: np.random.Generator) -> dict[str, Any]:
    """What `EXPRES_EMBEDDING_DTYPE=float16` costs: exact top-5 over float16-rounded embeddings against
    the float32 top-5, on clustered data (near neighbours are what rounding could reorder)."""
    data, queries = _clustered(dim, size, repeats, rng)
    exact = _top_k(data, queries)
    rounded = _top_k(data.astype(np.float16).astype(np.float32), queries)
    return {"N": size, "recall_at_5": _recall(rounded, exact), "bytes_per_embedding": dim * 2}


def bench_ivf(
    dim: int, size: int, repeats: int, rng: np.random.Generator, nlist: int | None = None
) -> dict[str, Any]:
    """IVF-Flat latency and recall@5 against exact search on clustered data; `nlist` defaults to
    4 sqrt(N) (at most 2048), trained (as the store does) on a sample of 64 points per cell."""
    data, queries = _clustered(dim, size, repeats, rng)
    exact = _top_k(data, queries)
    exact_similarity = _mean_similarity(data, queries, exact)
    # 4 sqrt(N) as FAISS advises, capped: k-means over 4000 cells at 10^6 takes many CPU-minutes here.
    nlist = nlist or min(int(4 * np.sqrt(size)), 2048)
    index = IvfIndex(dim, nlist=nlist, nprobe=8)
    index.train_size = size  # train once, when everything is in, as a restart would
    started = time.perf_counter()
    metas = [RowMeta("t", "d", "policy", "e", 0)] * size
    index.add(list(range(size)), data, metas)
    build_s = time.perf_counter() - started
    del data
    figures: dict[str, Any] = {
        "N": size,
        "nlist": nlist,
        "build_s": build_s,
        "exact_top5_mean_similarity": exact_similarity,
        "by_nprobe": [],
    }
    for nprobe in (8, 16, 32):
        index.nprobe = nprobe
        samples, found = [], []
        for query in queries:
            began = time.perf_counter()
            _, ids = index.search(query[None, :], K, RowFilter())
            samples.append(time.perf_counter() - began)
            found.append(ids[0])
        figures["by_nprobe"].append(
            {"nprobe": nprobe, "recall_at_5": _recall(np.stack(found), exact), **_percentiles(samples)}
        )
    return figures


QUANTISED_BLOCK = 10  # calls per store before the rotation switches (see _time_in_rotation)


QUANTISED_KINDS = ("sq8", "binary")


def bench_quantised(dim: int, size: int, repeats: int, rng: np.random.Generator) -> dict[str, Any]:
    """The quantised indexes (`sq8`, `binary`) against `exact` on the same clustered data (both buffers,
    N each), side by side: in-process search and HTTP retrieve timed in rotation, and recall@5 of each
    quantised scan with its exact re-rank against exact float32 search. The HTTP rotation also times
    the floor under those requests (`http_floor`): a no-op app under the same uvicorn, and the service's
    `GET /healthz`."""
    from expres.schemas.memory import RetrieveRequest

    buffers: tuple[BufferName, ...] = ("success", "failure")
    kinds = ("exact", *QUANTISED_KINDS)
    data = {buffer: _clustered(dim, size, repeats, rng) for buffer in buffers}
    with tempfile.TemporaryDirectory() as directory:
        settings = {
            kind: MemorySettings(
                data_dir=Path(directory) / kind,
                embedding_dim=dim,
                success_capacity=size,
                failure_capacity=size,
                sqlite_synchronous="NORMAL",
                index_kind=kind,
            )
            for kind in kinds
        }
        stores = {kind: ExperienceStore.open(value) for kind, value in settings.items()}
        for store in stores.values():
            for buffer, (vectors, _) in data.items():
                for start in range(0, size, 2000):
                    store.insert(_items(vectors[start : start + 2000], buffer == "success", start))
        found: dict[str, list[np.ndarray]] = {kind: [] for kind in kinds}
        for buffer, (_, queries) in data.items():
            for kind, store in stores.items():
                found[kind].append(store.search(buffer, queries, K, RowFilter()).ids)
        exact_ids = np.concatenate(found["exact"])
        query = data["success"][1][:1]

        def searcher(store: ExperienceStore) -> Callable[[], None]:
            def search() -> None:
                store.search("success", query, K, RowFilter())
                store.search("failure", query, K, RowFilter())

            return search

        in_process = _time_in_rotation(
            [searcher(stores[kind]) for kind in kinds], repeats, block=QUANTISED_BLOCK
        )
        for store in stores.values():
            store.close()
        children = {kind: _memory_child(value) for kind, value in settings.items()}
        body = RetrieveRequest(queries=query.tolist(), encoder_id=ENCODER, k=K).model_dump_json().encode()
        try:
            for child in children.values():
                child.start(wait_for="/readyz", timeout_s=600)
            with (
                NoopServer(log_path=Path(directory) / "noop.log") as noop,
                KeepAliveClient(noop.url) as floor,
            ):
                clients = [KeepAliveClient(children[kind].url) for kind in kinds]
                try:
                    # The HTTP stack's floor in the same rotation: the no-op app under the same server,
                    # and the service's cheapest route (on the last store's connection).
                    *http, noop_floor, service_floor = _time_in_rotation(
                        [functools.partial(client.post, "/v1/retrieve", body) for client in clients]
                        + [functools.partial(floor.get, "/"), functools.partial(clients[-1].get, "/healthz")],
                        repeats,
                        block=QUANTISED_BLOCK,
                    )
                finally:
                    for client in clients:
                        client.close()
        finally:
            for child in children.values():
                child.stop(grace_s=30)
    return {
        "N_per_buffer": size,
        "kinds": {
            kind: {
                "recall_at_5": _recall(np.concatenate(found[kind]), exact_ids),
                "in_process": in_process[index],
                "http": http[index],
            }
            for index, kind in enumerate(kinds)
        },
        "http_floor": {"noop_app": noop_floor, "service_healthz": service_floor},
    }


REAL_NOISE = 0.3  # of each action bound: attempts that vary as a robot's do, not one replayed path
REAL_FRAME_EVERY = 2  # frames of an episode, one in this many (the robot queries every few steps)
REAL_HELD_OUT = 0.1  # share of episodes whose frames are the queries, never indexed
BINARY_RERANK_SIZES = (32, 64, 128, 256)  # `binary` short lists whose real-frame recall is printed


def real_frame_embeddings(episodes_per_task: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit embeddings of real frames (noisy expert episodes of every task in `target` and `source`,
    seeds 50,000 + i, no layout a report uses), by the shipped checkpoint's frozen encoder; returns
    (embeddings, episode index of each row)."""
    from expres.clients.sim.rollout import make_env, run_expert_episode
    from expres.clients.sim.tasks import task_names
    from expres.services.policy.embedded import load_policy

    policy = load_policy(None)
    rows, episodes = [], []
    for domain in ("target", "source"):
        for task in task_names():
            env = make_env(task=task, domain=domain)
            try:
                for seed in range(episodes_per_task):
                    episode = run_expert_episode(task, domain, 50_000 + seed, noise=REAL_NOISE, env=env)
                    embedded = policy.embed(episode["images"][::REAL_FRAME_EVERY])
                    rows.append(embedded)
                    episodes += [len(rows) - 1] * len(embedded)
            finally:
                env.close()
    embeddings = np.concatenate(rows).astype(np.float32)
    return embeddings / np.linalg.norm(embeddings, axis=1, keepdims=True), np.asarray(episodes)


def bench_real_recall(episodes_per_task: int, repeats: int, rng: np.random.Generator) -> dict[str, Any]:
    """recall@5 of each quantised index against exact search on real frame embeddings: the frames of
    a held-out tenth of the episodes query an index of the others' (a robot's frame against what its
    site stored), one buffer; and of `binary` at each short-list size of `BINARY_RERANK_SIZES`."""
    from expres.services.memory.index import BinaryIndex, make_index

    embeddings, episodes = real_frame_embeddings(episodes_per_task)
    held_out = rng.choice(
        episodes.max() + 1, size=max(1, int(REAL_HELD_OUT * (episodes.max() + 1))), replace=False
    )
    is_query = np.isin(episodes, held_out)
    data = embeddings[~is_query]
    queries = embeddings[is_query][
        rng.choice(int(is_query.sum()), min(repeats, int(is_query.sum())), replace=False)
    ]
    metas = [RowMeta("task", "site", "policy", f"e{e}", 0) for e in episodes[~is_query]]
    found: dict[str, np.ndarray] = {}
    similarity = 0.0
    for kind in ("exact", *QUANTISED_KINDS):
        index = make_index(kind, data.shape[1], nlist=1, nprobe=1)
        index.add(list(range(len(data))), data, metas)
        similarities, found[kind] = index.search(queries, K, RowFilter())
        if kind == "exact":
            similarity = float(similarities.mean())
    by_rerank = {}
    for size in BINARY_RERANK_SIZES:
        index = BinaryIndex(data.shape[1], size)
        index.add(list(range(len(data))), data, metas)
        by_rerank[size] = _recall(index.search(queries, K, RowFilter())[1], found["exact"])
    return {
        "frames_indexed": len(data),
        "queries": len(queries),
        "exact_top5_mean_similarity": similarity,
        "recall_at_5": {kind: _recall(found[kind], found["exact"]) for kind in QUANTISED_KINDS},
        "binary_recall_at_5_by_rerank": by_rerank,
    }


def _print_table(results: dict[str, Any]) -> None:
    insert = results["insert"]
    print(f"insert: {insert['experiences_per_s']:.0f} experiences/s (batches of 64, synchronous=FULL)")
    print(f"\nretrieve top-{K} from both buffers, one query (ms, p50 / p99):")
    print(
        f"{'N/buffer':>9} {'search':>15} {'numpy':>15} {'faiss flat':>15} {'retrieve()':>15} {'HTTP':>15}"
        f" {'HTTP (httpx)':>15} {'search/numpy':>12} {'start s':>8}"
    )
    for row in results["retrieve"]:
        cells = [
            row[key]
            for key in (
                "in_process_search",
                "numpy_brute_force",
                "faiss_index_flat_ip",
                "in_process_retrieve",
                "http_retrieve",
                "http_retrieve_httpx",
            )
        ]
        print(
            f"{row['N_per_buffer']:>9} "
            + " ".join(f"{c['p50_ms']:>7.3f}/{c['p99_ms']:<7.3f}" for c in cells)
            + f" {row['search_over_numpy']:>12.2f} {row['service_start_s']:>8.1f}"
        )
    for row in results["float16"]:
        print(
            f"\nfloat16 storage at N={row['N']}: exact recall@5 {row['recall_at_5']:.4f} against float32, "
            f"{row['bytes_per_embedding']} bytes per embedding (float32: twice that)"
        )
    for row in results.get("quantised", []):
        print(
            f"\nquantised scans against exact at N={row['N_per_buffer']} per buffer (clustered data, both "
            f"buffers, top-{K}; p50 / p99 ms):"
        )
        print(f"  {'index':8} {'recall@5':>9} {'in process':>17} {'HTTP':>17}")
        for kind, figures in row["kinds"].items():
            local, http = figures["in_process"], figures["http"]
            print(
                f"  {kind:8} {figures['recall_at_5']:>9.4f} {local['p50_ms']:>8.3f}/{local['p99_ms']:<8.3f} "
                f"{http['p50_ms']:>8.3f}/{http['p99_ms']:<8.3f}"
            )
        noop, healthz = row["http_floor"]["noop_app"], row["http_floor"]["service_healthz"]
        print(
            f"  the HTTP floor in the same rotation: a no-op app under the same uvicorn "
            f"{noop['p50_ms']:.3f}/{noop['p99_ms']:.3f}, the service's GET /healthz "
            f"{healthz['p50_ms']:.3f}/{healthz['p99_ms']:.3f}"
        )
    real = results.get("real_recall")
    if real is not None:
        recalls = ", ".join(f"{kind} {value:.4f}" for kind, value in real["recall_at_5"].items())
        by_rerank = ", ".join(
            f"{size} {value:.4f}" for size, value in real["binary_recall_at_5_by_rerank"].items()
        )
        print(
            f"\nreal frames: {real['queries']} queries of held-out episodes against {real['frames_indexed']} "
            f"indexed frames (exact top-5 mean similarity {real['exact_top5_mean_similarity']:.3f}): "
            f"recall@5 {recalls}; binary by short list (EXPRES_BINARY_RERANK) {by_rerank}"
        )
    for ivf in results["ivf"]:
        print(
            f"\nIVF-Flat at N={ivf['N']} (nlist {ivf['nlist']}, built in {ivf['build_s']:.0f} s; exact top-5 "
            f"mean similarity {ivf['exact_top5_mean_similarity']:.2f}), one query:"
        )
        for entry in ivf["by_nprobe"]:
            print(
                f"  nprobe {entry['nprobe']:>3}: recall@5 {entry['recall_at_5']:.3f}, "
                f"p50 {entry['p50_ms']:.2f} ms, p99 {entry['p99_ms']:.2f} ms"
            )


def parse_sizes(text: str, option: str) -> list[int]:
    """ "50,10000" -> [50, 10000]; an empty string -> [] (skip); anything else is an error naming option."""
    try:
        sizes = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        sizes = [0]
    if any(size < 1 for size in sizes):
        raise SystemExit(
            f"{option}: expected comma-separated positive integers (or '' to skip), got {text!r}"
        )
    return sizes


def run_benchmark(args: argparse.Namespace) -> int:
    rng = np.random.default_rng(args.seed)
    sizes = parse_sizes(args.sizes, "--sizes")
    approx = parse_sizes(args.approx_sizes, "--approx-sizes")
    results: dict[str, Any] = {"dim": args.dim, "cpu_count": os.cpu_count()}
    results["insert"] = bench_insert(args.dim, args.inserts, rng)
    results["retrieve"] = [bench_retrieve(args.dim, size, args.queries, rng) for size in sizes]
    results["float16"] = [bench_float16(args.dim, size, args.queries, rng) for size in sizes if size >= 1000]
    results["quantised"] = [
        bench_quantised(args.dim, size, args.queries, rng) for size in sizes if size >= 1000
    ]
    results["ivf"] = [bench_ivf(args.dim, size, args.queries, rng, args.ivf_nlist) for size in approx]
    if args.real_episodes:
        results["real_recall"] = bench_real_recall(args.real_episodes, args.queries, rng)
    if args.json:
        print(json.dumps(results, indent=2))
    else:
        _print_table(results)
    return 0
