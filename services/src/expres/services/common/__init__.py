"""HTTP plumbing shared by every ExpReS service; import from the modules:

- `expres.services.common.app.create_service_app`: a FastAPI app with the project's conventions wired:
  bearer-token auth (health endpoints exempt), one error format, request ids in structured JSON logs,
  Prometheus `/metrics` and a request-body size limit.
- `expres.services.common.settings.ServiceSettings`: the settings base every service extends (`EXPRES_*`).
- `expres.services.common.exceptions`: `ServiceError`, `InvalidInputError`, `NotFoundError`, `ConflictError`,
  `UnavailableError`: what a plain-Python core raises, answered as 422/404/409/503.
- `expres.services.common.serve`: `add_serve_arguments`, `run_service`, what `expres serve NAME` calls.

The package itself imports nothing, so `import expres.services.common.serve` from a CLI module does not import
FastAPI.
"""
