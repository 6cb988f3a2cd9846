"""Defaults every layer shares: where the services listen (the ports and URLs that the SDK, the CLI,
the services' settings and the supervisor read), the default site and the receding horizon (plain
constants, so any layer may import them)."""

from __future__ import annotations

HOST = "127.0.0.1"
INFERENCE_PORT = 8000
MEMORY_PORT = 8001
TRAINER_PORT = 8002
DEFAULT_PORTS = {"inference": INFERENCE_PORT, "memory": MEMORY_PORT, "trainer": TRAINER_PORT}


def local_url(port: int, host: str = HOST) -> str:
    return f"http://{host}:{port}"


# The site of experiences, jobs and adapters that name none: a one-site deployment never names it.
DEFAULT_SITE = "deployment"

# The receding horizon: actions of a chunk a robot executes before it asks again (paper section 6
# suggests re-querying every 3-5 steps; the probe of the embedded policy found 1-2 fail). A checkpoint
# records its own (`execute_steps`); this is what one without a record, and every client, starts from.
EXECUTE_STEPS = 4

INFERENCE_URL = local_url(INFERENCE_PORT)
MEMORY_URL = local_url(MEMORY_PORT)
