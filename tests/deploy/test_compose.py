"""docker-compose.yml and docker/Dockerfile checked against the project itself, without Docker.

A compose file drifts silently: a renamed subcommand, a port default that moved, an `EXPRES_` variable
that no settings class reads (pydantic-settings ignores unknown ones) all pass `docker compose config`
and fail only at deployment. Here each service's command is parsed by the real `expres` parser, its
environment is matched against its settings class, and ports, volumes, healthchecks and dependencies
are matched against each other.
"""

from __future__ import annotations

import argparse
import fnmatch
import importlib
import inspect
import json
import re
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import pytest

yaml = pytest.importorskip("yaml")
pytest.importorskip("pydantic_settings")

from expres.clients.cli import build_parser  # noqa: E402
from expres.services.common.settings import ServiceSettings  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[2]
COMPOSE_FILE = REPO_ROOT / "docker-compose.yml"
DOCKERFILE = REPO_ROOT / "docker" / "Dockerfile"
ENV_PREFIX = "EXPRES_"
SECRETS = ("EXPRES_API_KEY",)
_VARIABLE = re.compile(r"\$\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:?[-?])(?P<arg>[^}]*))?\}")


def interpolate(value: str) -> str:
    """Compose's `${VAR}`, `${VAR:-default}` and `${VAR:?message}` as they resolve with nothing set."""

    def resolve(match: re.Match[str]) -> str:
        return match.group("arg") if match.group("op") in (":-", "-") else ""

    return _VARIABLE.sub(resolve, value)


def _compose() -> dict[str, Any]:
    return yaml.safe_load(COMPOSE_FILE.read_text())


COMPOSE = _compose()
ALL_SERVICES: dict[str, dict[str, Any]] = COMPOSE["services"]
# The services that run an `expres` command from the project's image (all but the fleet's PostgreSQL).
SERVICES: dict[str, dict[str, Any]] = {
    name: service
    for name, service in ALL_SERVICES.items()
    if service.get("build", {}).get("dockerfile") == "docker/Dockerfile"
}
FLEET = {name for name, service in ALL_SERVICES.items() if "fleet" in service.get("profiles", [])}


def _parse_command(service: dict[str, Any]) -> argparse.Namespace:
    command = service["command"]
    assert isinstance(command, list), "command must be an exec-form list so no shell re-splits it"
    argv = [interpolate(str(part)) for part in command]
    try:
        return build_parser().parse_args(argv)
    except SystemExit as exc:  # argparse's way of saying "no such command or option"
        pytest.fail(f"`expres {' '.join(argv)}` is not a valid command (argparse exit {exc.code})")


def _settings_class(target: str) -> type[ServiceSettings]:
    module = importlib.import_module(f"expres.services.{target}.config")
    classes = [
        obj
        for obj in vars(module).values()
        if inspect.isclass(obj) and issubclass(obj, ServiceSettings) and obj.__module__ == module.__name__
    ]
    assert len(classes) == 1, (
        f"expres.services.{target}.config should define one settings class, found {classes}"
    )
    return classes[0]


def _environment(service: dict[str, Any]) -> dict[str, str | None]:
    environment = service.get("environment") or {}
    if isinstance(environment, list):  # the `- NAME=value` form
        environment = dict(item.split("=", 1) if "=" in item else (item, None) for item in environment)
    return {name: None if value is None else str(value) for name, value in environment.items()}


def _container_ports(service: dict[str, Any]) -> list[int]:
    """Container side of each `ports` entry: `[HOST_IP:]HOST_PORT:CONTAINER_PORT[/tcp]`."""
    ports = []
    for entry in service.get("ports", []):
        resolved = interpolate(str(entry)).split("/")[0]
        ports.append(int(resolved.rsplit(":", 1)[-1]))
    return ports


def _healthcheck_url(service: dict[str, Any]) -> str:
    test = service["healthcheck"]["test"]
    command = " ".join(test) if isinstance(test, list) else test
    match = re.search(r"https?://[^'\" ]+", command)
    assert match, f"healthcheck does not name a URL: {command}"
    return match.group(0)


def _service_ids() -> list[str]:
    return sorted(SERVICES)


def test_compose_defines_the_three_services_and_a_gpu_profile():
    assert {"memory", "inference", "trainer"} <= set(SERVICES)
    gpu_services = [name for name, service in SERVICES.items() if "gpu" in service.get("profiles", [])]
    assert gpu_services, "an optional `gpu` profile should exist"
    for name in gpu_services:
        devices = SERVICES[name]["deploy"]["resources"]["reservations"]["devices"]
        assert any("gpu" in device.get("capabilities", []) for device in devices), name
    for name in ("memory", "inference", "trainer"):
        assert "profiles" not in SERVICES[name], f"{name} must start with a plain `docker compose up`"


@pytest.mark.parametrize("name", _service_ids())
def test_command_is_a_real_expres_serve_subcommand(name):
    args = _parse_command(SERVICES[name])
    assert args.command == "serve", f"{name} should run `expres serve ...`"
    assert callable(args.func)
    assert args.serve_target in {"memory", "inference", "trainer"}


@pytest.mark.parametrize("name", _service_ids())
def test_environment_names_are_settings_fields(name):
    service = SERVICES[name]
    settings_class = _settings_class(_parse_command(service).serve_target)
    assert settings_class.model_config.get("env_prefix") == ENV_PREFIX
    fields = set(settings_class.model_fields)
    for variable in _environment(service):
        assert variable.startswith(ENV_PREFIX), f"{name}: {variable} does not carry the {ENV_PREFIX} prefix"
        field = variable[len(ENV_PREFIX) :].lower()
        assert field in fields, (
            f"{name}: {variable} is read by no field of {settings_class.__name__} (pydantic-settings would "
            f"ignore it silently); fields: {sorted(fields)}"
        )


@pytest.mark.parametrize("name", _service_ids())
def test_secrets_are_required_not_defaulted(name):
    environment = _environment(SERVICES[name])
    for secret in SECRETS:
        assert secret in environment, f"{name} must receive {secret}"
        value = environment[secret] or ""
        assert re.fullmatch(r"\$\{" + secret + r":\?[^}]+\}", value), (
            f"{name}: {secret} must be `${{{secret}:?message}}` so compose refuses to start without it, "
            f"got {value!r}"
        )


@pytest.mark.parametrize("name", _service_ids())
def test_port_command_settings_and_healthcheck_agree(name):
    service = SERVICES[name]
    args = _parse_command(service)
    settings_class = _settings_class(args.serve_target)
    default_port = settings_class.model_fields["port"].default
    port = args.port if getattr(args, "port", None) is not None else default_port
    assert port == default_port, (
        f"{name} listens on {port} but {settings_class.__name__}.port defaults to {default_port}: "
        "the documented port and the deployed one should be the same"
    )
    assert _container_ports(service) == [port], f"{name}: published container port should be {port}"
    url = urlsplit(_healthcheck_url(service))
    assert (url.hostname, url.port, url.path) == ("127.0.0.1", port, "/healthz"), url.geturl()
    # The service must listen beyond loopback inside its container for the published port to reach it.
    host = _environment(service).get("EXPRES_HOST") or getattr(args, "host", None)
    assert host == "0.0.0.0" or _dockerfile_env().get("EXPRES_HOST") == "0.0.0.0"
    healthcheck = service["healthcheck"]
    assert healthcheck["test"][0] == "CMD" and healthcheck["test"][1] == "python3", (
        "healthchecks run the image's python3 (curl is not in the image)"
    )
    assert {"interval", "timeout", "retries"} <= set(healthcheck)


def _serve_target(name: str) -> str:
    return _parse_command(SERVICES[name]).serve_target


def test_memory_url_points_at_the_memory_service():
    """Outside the fleet: the one `memory`. In the fleet: every memory replica of the fleet, each of
    them waited for (the SDK fails over between them)."""
    memory_port = _parse_command(SERVICES["memory"]).port
    fleet_memories = {name for name in FLEET & set(SERVICES) if _serve_target(name) == "memory"}
    for name, service in SERVICES.items():
        if _serve_target(name) == "memory":
            continue
        url = _environment(service).get("EXPRES_MEMORY_URL")
        assert url is not None, f"{name} needs EXPRES_MEMORY_URL"
        targets = [urlsplit(part.strip()) for part in interpolate(url).split(",")]
        expected = fleet_memories if name in FLEET else {"memory"}
        assert {parts.hostname for parts in targets} == expected, f"{name}: {url}"
        assert len(targets) == len(expected) and all(parts.port == memory_port for parts in targets), url
        depends = service.get("depends_on", {})
        for memory in expected:
            assert (
                isinstance(depends, dict) and depends.get(memory, {}).get("condition") == "service_healthy"
            ), f"{name} must wait for {memory} to be healthy"


def test_the_fleet_profile_is_postgres_and_two_of_each_service_on_it():
    assert "postgres" in FLEET
    targets = sorted(_serve_target(name) for name in FLEET - {"postgres"})
    assert targets == ["inference", "inference", "memory", "memory", "trainer", "trainer"]
    postgres = ALL_SERVICES["postgres"]
    assert postgres["build"]["dockerfile"] == "docker/postgres.Dockerfile"
    assert (REPO_ROOT / "docker" / "postgres.Dockerfile").exists()
    assert "pg_isready" in postgres["healthcheck"]["test"]
    # Not `:?`-required (compose interpolates every profile's services, so the default profile would
    # refuse to start); never defaulted to a value; the container refuses an empty one.
    password = postgres["environment"]["POSTGRES_PASSWORD"]
    assert password == "${EXPRES_POSTGRES_PASSWORD:-}", password
    entrypoint = (REPO_ROOT / "docker" / "postgres-entrypoint.sh").read_text()
    assert 'if [ -z "${POSTGRES_PASSWORD:-}" ]' in entrypoint and "exit 1" in entrypoint
    memories = [name for name in FLEET - {"postgres"} if _serve_target(name) == "memory"]
    urls = {_environment(SERVICES[name])["EXPRES_DATABASE_URL"] for name in memories}
    assert len(urls) == 1, "every memory replica on the same database"
    (url,) = urls
    assert interpolate(url).startswith("postgresql+psycopg://expres:@postgres:5432/expres")
    assert "${EXPRES_POSTGRES_PASSWORD:-}@" in url  # the same secret, never a default
    data = {_mounts(SERVICES[name])["/data"] for name in memories}
    assert len(data) == 1, "the memory replicas share the adapter files' volume"
    for name in memories:
        depends = SERVICES[name]["depends_on"]
        assert depends["postgres"]["condition"] == "service_healthy", name
    published = [
        interpolate(str(port)).rsplit(":", 1)[0] for s in ALL_SERVICES.values() for port in s.get("ports", [])
    ]
    assert len(published) == len(set(published)), "no two services publish the same host port"


# What docs/deployment.md has a new operator export: the admin key and the two service keys.
KEYS = {"EXPRES_API_KEY": "k", "EXPRES_INFERENCE_KEY": "i", "EXPRES_TRAINER_KEY": "t"}


@pytest.mark.parametrize("name", _service_ids())
def test_each_service_uses_issued_keys_and_its_own_key_to_the_memory(name):
    environment = _environment(SERVICES[name])
    assert environment.get("EXPRES_AUTH_KEYS") == "true", name
    target = _serve_target(name)
    if target == "memory":
        held = json.loads(_VARIABLE.sub(lambda m: KEYS[m.group("name")], environment["EXPRES_SERVICE_KEYS"]))
        assert held == {"inference": "i", "trainer": "t"}
    else:
        own = {"inference": "${EXPRES_INFERENCE_KEY:?", "trainer": "${EXPRES_TRAINER_KEY:?"}[target]
        assert environment["EXPRES_MEMORY_API_KEY"].startswith(own), name


def test_compose_itself_accepts_the_file():
    """`docker compose config` (or docker-compose v1), where a compose binary is installed."""
    import shutil
    import subprocess

    if shutil.which("docker-compose"):
        command = ["docker-compose"]
    elif (
        shutil.which("docker")
        and subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0
    ):
        command = ["docker", "compose"]
    else:
        pytest.skip("no docker compose / docker-compose binary")
    path = {"PATH": "/usr/bin:/bin:/usr/local/bin"}
    # Each profile with only the variables its docs set (docs/deployment.md, docs/fleet.md).
    for profile, variables in (
        ([], KEYS),
        (["--profile", "gpu"], KEYS),
        (["--profile", "fleet"], {**KEYS, "EXPRES_POSTGRES_PASSWORD": "p"}),
    ):
        for action in (["config", "-q"], ["config", "--services"]):
            result = subprocess.run(
                [*command, "-f", str(COMPOSE_FILE), *profile, *action],
                capture_output=True,
                text=True,
                env={**path, **variables},
            )
            assert result.returncode == 0, f"{profile} {action}: {result.stderr}"
    env = path
    missing = subprocess.run(
        [*command, "-f", str(COMPOSE_FILE), "config", "-q"],
        capture_output=True,
        text=True,
        env={"PATH": env["PATH"]},
    )
    assert missing.returncode != 0 and "EXPRES_API_KEY" in missing.stderr


def _mounts(service: dict[str, Any]) -> dict[str, str]:
    """Container path -> source (a named volume or a host path) of each `volumes` entry."""
    mounts = {}
    for entry in service.get("volumes", []):
        if isinstance(entry, dict):
            mounts[entry["target"]] = entry["source"]
        else:
            source, target = interpolate(entry).split(":")[:2]
            mounts[target] = source
    return mounts


def test_volumes_are_declared_and_wired():
    declared = set(COMPOSE.get("volumes") or {})
    used = {source for source in _mounts(ALL_SERVICES["postgres"]).values()}
    for name, service in SERVICES.items():
        for target, source in _mounts(service).items():
            if not source.startswith((".", "/", "~")):
                assert source in declared, f"{name}: volume {source} is not declared at the top level"
                used.add(source)
            assert target.startswith("/"), f"{name}: mount target {target} is not absolute"
        data_dir = _environment(service).get("EXPRES_DATA_DIR") or _dockerfile_env().get("EXPRES_DATA_DIR")
        assert data_dir in _mounts(service), f"{name}: its data directory {data_dir} is not a volume"
    assert declared == used, f"declared but unused volumes: {sorted(declared - used)}"
    memory_data = _mounts(SERVICES["memory"])[_environment(SERVICES["memory"])["EXPRES_DATA_DIR"] or ""]
    others = {_mounts(s).get("/data") for n, s in SERVICES.items() if n != "memory"}
    assert memory_data not in others, "the memory store must not share its volume with other services"
    for name in ("inference", "trainer"):
        assert "/models" in _mounts(SERVICES[name]), f"{name}: no model volume for another checkpoint"


def test_unset_checkpoint_means_the_shipped_one():
    # `EXPRES_CHECKPOINT:` with no value passes the host's variable through and leaves it unset when the
    # host has none, so the image's shipped checkpoint is used; an empty string would not mean that.
    for name in ("inference", "trainer"):
        environment = _environment(SERVICES[name])
        if "EXPRES_CHECKPOINT" in environment:
            assert environment["EXPRES_CHECKPOINT"] is None, name


def test_image_is_built_from_the_dockerfile_with_a_base_image_argument():
    for name, service in SERVICES.items():
        build = service["build"]
        assert (REPO_ROOT / build["context"] / build["dockerfile"]).resolve() == DOCKERFILE, name
        assert "BASE_IMAGE" in build.get("args", {}), name
        wheelhouse = build["args"].get("WHEELHOUSE", "build/wheelhouse")
        assert fnmatch.fnmatch(wheelhouse, "build/wheelhouse*"), (
            f"{name}: .dockerignore does not send {wheelhouse}"
        )
    text = DOCKERFILE.read_text()
    assert re.search(r"^ARG BASE_IMAGE=python:3\.11-slim$", text, re.M)
    assert re.search(r'^ENTRYPOINT \["expres"\]$', text, re.M)
    user = re.findall(r"^USER (\S+)$", text, re.M)
    assert user and user[-1] not in ("root", "0"), "the runtime stage must run as a non-root user"
    assert len(re.findall(r"^FROM ", text, re.M)) >= 2, (
        "multi-stage: build tools stay out of the runtime image"
    )
    assert "--no-index" in text or "PIP_NO_INDEX=1" in text, "the build must install from the wheelhouse only"


def _dockerfile_env() -> dict[str, str]:
    """`ENV` of the Dockerfile's last stage (`ENV A=1 \\ B=2` form)."""
    text = DOCKERFILE.read_text().replace("\\\n", " ")
    last_stage = text.split("\nFROM ")[-1]
    environment: dict[str, str] = {}
    for line in re.findall(r"^ENV (.+)$", last_stage, re.M):
        environment.update(dict(pair.split("=", 1) for pair in line.split()))
    return environment


def test_dockerfile_environment_names_are_shared_settings_fields():
    fields = set(ServiceSettings.model_fields)
    for variable in _dockerfile_env():
        if variable.startswith(ENV_PREFIX):
            assert variable[len(ENV_PREFIX) :].lower() in fields, variable


def test_dockerignore_sends_the_wheelhouse_and_not_the_venv():
    text = (REPO_ROOT / ".dockerignore").read_text()
    lines = [line.strip() for line in text.splitlines() if line.strip() and not line.startswith("#")]
    assert "!build/wheelhouse*" in lines
    assert lines[0] == "**", "everything is excluded first, then only what the image needs is let in"
    assert not any(line.startswith("!.venv") for line in lines)


def test_interpolate_resolves_like_compose_with_nothing_set():
    assert interpolate("${A:-127.0.0.1:8001}:8001") == "127.0.0.1:8001:8001"
    assert interpolate("${A:?set A}") == ""
    assert interpolate("x${A}y") == "xy"
