"""HTTP plumbing shared by every ExpReS service.

- `create_service_app` (`services.common.app`): a FastAPI app with the project's conventions wired:
  bearer-token auth (health endpoints exempt), one error format, request ids in structured JSON logs,
  Prometheus `/metrics` and a request-body size limit.
- `ServiceSettings` (`services.common.settings`): the settings base every service extends (`EXPRES_*`).
- `ServiceError`, `InvalidInputError`, `NotFoundError`, `ConflictError`, `UnavailableError`
  (`services.common.exceptions`): what a plain-Python core raises, answered as 422/404/409/503.
- `add_serve_arguments`, `run_service` (`services.common.serve`): what `expres serve NAME` calls.

The names are resolved on first use (PEP 562) so that `import services.common.serve` from a CLI module
does not import FastAPI.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "create_service_app": "services.common.app",
    "ReadinessCheck": "services.common.app",
    "ServiceSettings": "services.common.settings",
    "ServiceError": "services.common.exceptions",
    "InvalidInputError": "services.common.exceptions",
    "NotFoundError": "services.common.exceptions",
    "ConflictError": "services.common.exceptions",
    "UnavailableError": "services.common.exceptions",
    "add_serve_arguments": "services.common.serve",
    "run_service": "services.common.serve",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'services.common' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
