"""The settings every service shares, read from `EXPRES_*` environment variables."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from expres.schemas import defaults
from expres.services.common.limits import parse_limits

LogLevel = Literal["DEBUG", "INFO", "WARNING", "ERROR"]


class ServiceSettings(BaseSettings):
    """Base class of each service's settings; a service subclasses it and sets its own `port` default.

    Values come from keyword arguments first, then `EXPRES_<FIELD>` environment variables, then the
    defaults below.
    """

    model_config = SettingsConfigDict(env_prefix="EXPRES_", extra="ignore", validate_default=True)

    data_dir: Path = Field(default=Path("data"), description="Directory for the service's persistent state.")
    api_key: SecretStr | None = Field(
        default=None,
        description="When set, every endpoint except /healthz and /readyz requires "
        "`Authorization: Bearer <key>`, and services send it to each other.",
    )
    auth_keys: bool = Field(
        default=False,
        description="Accept the keys the memory service issued (`expres keys create`), each with its role; "
        "EXPRES_API_KEY stays valid beside them as the admin. See docs/security.md.",
    )
    auth_cache_s: float = Field(
        default=5.0,
        ge=0,
        le=300,
        description="How long a service keeps what it learnt about a key: a revoked key is refused by "
        "every service and replica within this many seconds.",
    )
    rate_limits: dict[str, str] = Field(
        default_factory=lambda: {"robot.act": "20/s burst 40", "robot.write": "20/s burst 40"},
        description="Per-key rate budgets by role (JSON): `ROLE.act` (act queries) and `ROLE.write` "
        "(outcomes, demonstrations, experiences) -> `RATE/s` or `RATE/s burst N`; over it, 429 with "
        "Retry-After. A role not listed is not limited; `{}` turns limits off. Per process (replica).",
    )
    tls_certfile: Path | None = Field(
        default=None, description="PEM certificate (chain): with `tls_keyfile`, the service speaks HTTPS."
    )
    tls_keyfile: Path | None = Field(default=None, description="PEM private key of `tls_certfile`.")
    log_level: LogLevel = Field(default="INFO", description="Minimum level of the JSON log lines.")
    max_request_bytes: int = Field(
        default=32 * 1024 * 1024, ge=1024, description="Request bodies larger than this are refused with 413."
    )
    host: str = Field(default=defaults.HOST, description="Interface `expres serve` binds to.")
    port: int = Field(
        default=defaults.INFERENCE_PORT, ge=1, le=65535, description="Port `expres serve` listens on."
    )

    @field_validator("rate_limits")
    @classmethod
    def _rates_parse(cls, value: dict[str, str]) -> dict[str, str]:
        parse_limits(value)  # raises naming the entry
        return value

    @model_validator(mode="after")
    def _tls_pair(self) -> ServiceSettings:
        if (self.tls_certfile is None) != (self.tls_keyfile is None):
            missing = "tls_keyfile" if self.tls_keyfile is None else "tls_certfile"
            raise ValueError(f"{missing} is missing: HTTPS needs both tls_certfile and tls_keyfile")
        for name in ("tls_certfile", "tls_keyfile"):
            path = getattr(self, name)
            if path is not None and not Path(path).is_file():
                raise ValueError(f"{name}: no file at {path}")
        return self

    @property
    def authenticates(self) -> bool:
        return self.api_key_value() is not None or self.auth_keys

    def api_key_value(self) -> str | None:
        """The API key in clear, or None when auth is off (an empty string also means off)."""
        if self.api_key is None:
            return None
        value = self.api_key.get_secret_value()
        return value or None


# Shared by the services that run torch (inference, trainer): one description, so the generated
# configuration table has one row for the variable.
TORCH_THREADS_DESCRIPTION = (
    "Torch intra-op CPU threads of the service; null: torch's default (all cores). 1 by default: on a "
    "small box shared by the three services, one thread beats two whose spinning barriers fight for "
    "the cores (`expres bench inference` shows it for serving; for the trainer, whose jobs run on a "
    "worker thread, `expres bench adapt` trained 100 steps in 9.9 s with two and 6.7 s with one)."
)


class MemoryCallerSettings(ServiceSettings):
    """The settings of a service that holds the policy and calls the memory service (inference, trainer)."""

    memory_url: str = Field(
        defaults.MEMORY_URL,
        description="Base URL of the memory service; several replicas comma-separated (the SDK fails over).",
    )
    memory_timeout_s: float = Field(10.0, gt=0, description="Timeout of each call to the memory service.")
    checkpoint: Path | None = Field(
        None, description="Base checkpoint directory; unset: the shipped default."
    )
    device: str = Field("cpu", description="Torch device of the policy (`cpu`, `cuda`, `cuda:1`, ...).")
    torch_threads: int | None = Field(1, ge=1, le=1024, description=TORCH_THREADS_DESCRIPTION)

    memory_api_key: SecretStr | None = Field(
        default=None,
        description="The key this service sends to the memory service (a `service` key); null: "
        "EXPRES_API_KEY.",
    )

    def memory_key_value(self) -> str | None:
        if self.memory_api_key is not None and self.memory_api_key.get_secret_value():
            return self.memory_api_key.get_secret_value()
        return self.api_key_value()
