"""Requests of docker/smoke.sh against a running stack, standard library only (runs on the host).

    python3 docker/smoke_act.py act http://127.0.0.1:18000 API_KEY      # inference
    python3 docker/smoke_act.py stored http://127.0.0.1:18001 API_KEY   # memory: prints the total stored

`act` sends a 224x224 PNG and an instruction and checks the answer is an H x 7 chunk of finite numbers,
that the same request without the API key is refused, and that an episode's outcome is written through
to the memory service (inference -> memory over the compose network, with the key). Exit status 0 only
if all hold.
"""

from __future__ import annotations

import base64
import json
import math
import struct
import sys
import urllib.error
import urllib.request
import zlib

ACTION_DIM = 7


def png_bytes(width: int, height: int) -> bytes:
    """A smooth RGB gradient as a PNG file: a valid camera-sized frame without Pillow on the host."""
    rows = b"".join(
        b"\x00" + bytes(channel for x in range(width) for channel in (x % 256, y % 256, (x + y) % 256))
        for y in range(height)
    )

    def chunk(kind: bytes, payload: bytes) -> bytes:
        return (
            struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))
        )

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(rows))
        + chunk(b"IEND", b"")
    )


def post(url: str, body: dict | None, api_key: str | None) -> tuple[int, dict]:
    """POST `body` as JSON (GET when it is None); the status and the decoded answer, errors included."""
    headers = {"Content-Type": "application/json"}
    if api_key:
        headers["Authorization"] = f"Bearer {api_key}"
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(
        url, data=data, headers=headers, method="GET" if body is None else "POST"
    )
    try:
        with urllib.request.urlopen(request, timeout=120) as response:
            return response.status, json.loads(response.read())
    except urllib.error.HTTPError as error:
        return error.code, json.loads(error.read() or b"{}")


def act(base_url: str, api_key: str) -> int:
    body = {
        "instruction": "put the mug on the plate",
        "image": base64.b64encode(png_bytes(224, 224)).decode(),
    }
    status, answer = post(f"{base_url}/v1/act", body, api_key)
    if status != 200:
        print(f"act: HTTP {status}: {answer}", file=sys.stderr)
        return 1
    actions = answer.get("actions")
    if not isinstance(actions, list) or not actions:
        print(f"act: actions is not a non-empty list: {actions!r}", file=sys.stderr)
        return 1
    problems = []
    if answer.get("chunk_size") != len(actions):
        problems.append(f"chunk_size {answer.get('chunk_size')} != {len(actions)} rows")
    for row in actions:
        if len(row) != ACTION_DIM or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in row):
            problems.append(f"row is not {ACTION_DIM} finite numbers: {row}")
            break
    if problems:
        print("act: " + "; ".join(problems), file=sys.stderr)
        return 1
    timing = answer.get("timing", {})
    print(
        f"act: HTTP 200, {len(actions)} x {ACTION_DIM} actions, checkpoint {answer.get('checkpoint_id')}, "
        f"adapter {answer.get('adapter_id')}, total {timing.get('total_ms', float('nan')):.1f} ms; "
        f"first action {[round(v, 4) for v in actions[0]]}"
    )
    unauthenticated, _ = post(f"{base_url}/v1/act", body, None)
    if unauthenticated != 401:
        print(f"act without the API key: expected HTTP 401, got {unauthenticated}", file=sys.stderr)
        return 1
    print("act without the API key: HTTP 401")
    return report_episode(base_url, api_key, body)


def report_episode(base_url: str, api_key: str, body: dict) -> int:
    """One query of an episode, then its outcome: the service writes the experience to memory."""
    episode = {**body, "episode_id": "docker-smoke", "step_index": 0}
    status, answer = post(f"{base_url}/v1/act", episode, api_key)
    if status != 200:
        print(f"act in an episode: HTTP {status}: {answer}", file=sys.stderr)
        return 1
    executed = answer["actions"][: answer["execute_steps"]]
    outcome = {"success": True, "executed_actions": executed, "task": "mug_on_plate"}
    status, answer = post(f"{base_url}/v1/episodes/docker-smoke/outcome", outcome, api_key)
    if status != 201 or not answer.get("experience_ids"):
        print(f"outcome: expected HTTP 201 with experience ids, got {status}: {answer}", file=sys.stderr)
        return 1
    print(
        f"outcome: HTTP 201, experiences {answer['experience_ids']} stored in the {answer['buffer']} buffer"
    )
    return 0


def stored(memory_url: str, api_key: str) -> int:
    status, answer = post(f"{memory_url}/v1/stats", None, api_key)
    if status != 200:
        print(f"stats: HTTP {status}: {answer}", file=sys.stderr)
        return 1
    print(answer["total"])
    return 0


if __name__ == "__main__":
    commands = {"act": act, "stored": stored}
    if len(sys.argv) != 4 or sys.argv[1] not in commands:
        sys.exit(__doc__)
    sys.exit(commands[sys.argv[1]](sys.argv[2], sys.argv[3]))
