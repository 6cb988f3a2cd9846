"""Domains: the look and layout of the workspace, as data.

A domain is a validated `DomainSpec` read from JSON or YAML. The presets live in `clients/src/expres/clients/sim/domains/`;
a user writes a new one in a file (usually `extends: target` plus the few fields that change) without
touching code. Unknown fields and out-of-range values are rejected with the field's path in the message.

Which fields need a recompile: `table.texture`, `background.texture`, object `variant`/`size_scale`/
`height_scale`, `distractors.count` and the number of lights change the model's structure; everything else
(colours, light placement, camera offset, reflectance, spawn regions) is applied to a compiled model.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

PRESET_DIR = Path(__file__).parent / "domains"
ARCHIVE_DIR = PRESET_DIR / "archive"  # earlier versions of presets, as NAME@VERSION.yaml

Unit = Annotated[float, Field(ge=0.0, le=1.0)]
Rgb = tuple[Unit, Unit, Unit]
Vec3 = tuple[float, float, float]

TextureKind = Literal["plain", "checker", "plaid", "grain", "noise"]

# Object roles that tasks use, and the shape variants each role can take.
OBJECT_VARIANTS: dict[str, tuple[str, ...]] = {
    "mug": ("classic",),
    "bowl": ("round", "wide"),
    "small_bowl": ("round", "wide"),
    "large_bowl": ("round", "wide"),
    "gray_bowl": ("round", "wide"),
    "gray_glass": ("tumbler",),
    "pringles_can": ("tall",),
    "sevenup_can": ("soda",),
    "pepsi_can": ("soda",),
}


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Surface(_Strict):
    colour: Rgb
    texture: TextureKind = "plain"
    texture_colour: Rgb = (0.0, 0.0, 0.0)
    texture_repeat: Annotated[float, Field(gt=0.0, le=50.0)] = 4.0
    reflectance: Unit = 0.0
    specular: Unit = 0.1
    shininess: Unit = 0.1


class Light(_Strict):
    pos: Vec3
    direction: Vec3 = (0.0, 0.0, -1.0)
    diffuse: Rgb = (0.6, 0.6, 0.6)
    specular: Rgb = (0.2, 0.2, 0.2)
    cast_shadow: bool = True

    @field_validator("direction")
    @classmethod
    def _nonzero(cls, value: Vec3) -> Vec3:
        if sum(c * c for c in value) < 1e-12:
            raise ValueError("direction must be a non-zero vector")
        return value


class Lighting(_Strict):
    ambient: Rgb = (0.25, 0.25, 0.25)
    headlight: Rgb = (0.15, 0.15, 0.15)
    lights: Annotated[list[Light], Field(min_length=1, max_length=4)]


Offset = Annotated[float, Field(ge=-0.15, le=0.15)]
Degrees = Annotated[float, Field(ge=-20.0, le=20.0)]


class Camera(_Strict):
    """Offsets of the third-person camera from its nominal pose, in the robot base frame."""

    pos_offset: tuple[Offset, Offset, Offset] = (0.0, 0.0, 0.0)
    # Rotation offsets about the camera's own axes: pan (yaw), tilt (pitch), roll.
    pan_deg: Degrees = 0.0
    tilt_deg: Degrees = 0.0
    roll_deg: Degrees = 0.0
    fovy: Annotated[float, Field(ge=20.0, le=90.0)] = 42.0


class ObjectStyle(_Strict):
    colour: Rgb | None = None
    label_colour: Rgb | None = None
    variant: str | None = None
    size_scale: Annotated[float, Field(ge=0.6, le=1.4)] = 1.0
    height_scale: Annotated[float, Field(ge=0.6, le=1.4)] = 1.0


class Distractors(_Strict):
    count: Annotated[int, Field(ge=0, le=4)] = 0
    colours: Annotated[list[Rgb], Field(min_length=1)] = [(0.8, 0.5, 0.2)]
    size: Annotated[float, Field(ge=0.015, le=0.04)] = 0.025


SpawnOffset = Annotated[float, Field(ge=-0.08, le=0.08)]


class Spawn(_Strict):
    """How each task's nominal spawn regions move: shifted by `offset` (m) and scaled about their centres."""

    offset: tuple[SpawnOffset, SpawnOffset] = (0.0, 0.0)
    scale: Annotated[float, Field(ge=0.5, le=1.25)] = 1.0


class DomainSpec(_Strict):
    name: Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")]
    # A preset that changes gets a new version; the old one stays loadable as `NAME@VERSION` (from
    # `domains/archive/`), so a report names exactly what it measured.
    version: Annotated[int, Field(ge=1, le=1000)] = 1
    description: str = ""
    table: Surface
    background: Surface
    lighting: Lighting
    camera: Camera = Camera()
    objects: dict[str, ObjectStyle] = {}
    distractors: Distractors = Distractors()
    spawn: Spawn = Spawn()

    @field_validator("objects")
    @classmethod
    def _known_objects(cls, value: dict[str, ObjectStyle]) -> dict[str, ObjectStyle]:
        for role, style in value.items():
            if role not in OBJECT_VARIANTS:
                raise ValueError(f"unknown object {role!r}; expected one of {sorted(OBJECT_VARIANTS)}")
            if style.variant is not None and style.variant not in OBJECT_VARIANTS[role]:
                raise ValueError(
                    f"objects.{role}.variant {style.variant!r} is not one of {list(OBJECT_VARIANTS[role])}"
                )
        return value

    @property
    def label(self) -> str:
        """`NAME@VERSION`: what a report records and what `load_domain` loads back."""
        return f"{self.name}@{self.version}"

    def style(self, role: str) -> ObjectStyle:
        return self.objects.get(role, ObjectStyle())

    def structure_key(self) -> str:
        """What must match for two domains to share one compiled model."""
        structural = {
            # Texture colours are baked into the texture image, so they are structure too.
            "table": _texture_key(self.table),
            "background": _texture_key(self.background),
            "lights": len(self.lighting.lights),
            "objects": {
                r: (s.variant, s.size_scale, s.height_scale) for r, s in sorted(self.objects.items())
            },
            "distractors": self.distractors.count,
        }
        return json.dumps(structural, sort_keys=True)


def _texture_key(surface: Surface) -> tuple[object, ...]:
    if surface.texture == "plain":
        return ("plain",)
    return (surface.texture, surface.texture_repeat, surface.colour, surface.texture_colour)


@dataclass(frozen=True)
class CameraRandomization:
    """Uniform jitter of the camera pose around a domain's own offsets (domain randomisation).

    Each episode draws its own pose: every position axis in +-`position_m`, pan, tilt and roll in
    +-`angle_deg`. Pre-training uses it so that the frozen encoder learns where objects are in the robot's
    frame whatever the exact mounting of the camera, which a deployed camera never matches.
    """

    position_m: float = 0.0
    angle_deg: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.position_m <= 0.1:
            raise ValueError(f"position_m must be in [0, 0.1], got {self.position_m!r}")
        if not 0.0 <= self.angle_deg <= 10.0:
            raise ValueError(f"angle_deg must be in [0, 10], got {self.angle_deg!r}")

    @property
    def enabled(self) -> bool:
        return self.position_m > 0.0 or self.angle_deg > 0.0

    def sample(self, domain: DomainSpec, rng: np.random.Generator) -> DomainSpec:
        """`domain` with its camera moved by one draw (the same domain when nothing is randomised)."""
        if not self.enabled:
            return domain
        cam = domain.camera
        position = rng.uniform(-self.position_m, self.position_m, 3)
        pan, tilt, roll = rng.uniform(-self.angle_deg, self.angle_deg, 3)
        camera = Camera(
            pos_offset=(
                cam.pos_offset[0] + float(position[0]),
                cam.pos_offset[1] + float(position[1]),
                cam.pos_offset[2] + float(position[2]),
            ),
            pan_deg=cam.pan_deg + float(pan),
            tilt_deg=cam.tilt_deg + float(tilt),
            roll_deg=cam.roll_deg + float(roll),
            fovy=cam.fovy,
        )
        return domain.model_copy(update={"camera": camera})


class DomainError(ValueError):
    """A domain name or file that cannot be used; the message says why and what was expected."""


def domain_names() -> list[str]:
    """The preset domains shipped with the simulator."""
    return sorted(path.stem for path in PRESET_DIR.glob("*.yaml"))


def _preset_path(reference: str) -> Path | None:
    """The file of a preset `NAME` (its current version) or `NAME@VERSION` (current or archived)."""
    name, _, version = reference.partition("@")
    if name not in domain_names():
        return None
    current = PRESET_DIR / f"{name}.yaml"
    if not version:
        return current
    if not version.isdigit():
        raise DomainError(f"domain {reference!r}: the version after @ must be a number")
    archived = ARCHIVE_DIR / f"{name}@{int(version)}.yaml"
    if archived.is_file():
        return archived
    if int(version) == _from_file(current, seen=()).version:
        return current
    versions = sorted(p.stem for p in ARCHIVE_DIR.glob(f"{name}@*.yaml"))
    raise DomainError(f"domain {name!r} has no version {version}; archived: {versions or 'none'}")


def load_domain(domain: str | Path | DomainSpec) -> DomainSpec:
    """A preset name (`target`: its current version; `target@1`: that version), a path to a JSON/YAML
    file, or a spec (returned as is)."""
    if isinstance(domain, DomainSpec):
        return domain
    text = str(domain)
    preset = _preset_path(text)
    if preset is not None:
        return _from_file(preset, seen=())
    path = Path(text)
    if path.suffix.lower() in (".json", ".yaml", ".yml"):
        if not path.is_file():
            raise DomainError(f"domain file {path} does not exist")
        return _from_file(path, seen=())
    raise DomainError(f"unknown domain {text!r}; expected one of {domain_names()} or a .json/.yaml file")


def _from_file(path: Path, seen: tuple[Path, ...]) -> DomainSpec:
    raw = _read_mapping(path)
    raw = _resolve_extends(raw, path, seen)
    raw.setdefault("name", path.stem.partition("@")[0])
    try:
        return DomainSpec.model_validate(raw)
    except ValidationError as exc:
        raise DomainError(f"invalid domain {path}:\n{_describe(exc)}") from None


def _read_mapping(path: Path) -> dict[str, Any]:
    text = path.read_text()
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except (json.JSONDecodeError, ValueError) as exc:
        raise DomainError(f"domain file {path} is not valid {path.suffix[1:].upper()}: {exc}") from None
    except Exception as exc:  # yaml.YAMLError lives in an optional import
        raise DomainError(f"domain file {path} is not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise DomainError(f"domain file {path} must hold a mapping of fields, got {type(data).__name__}")
    return data


def _resolve_extends(raw: dict[str, Any], path: Path, seen: tuple[Path, ...]) -> dict[str, Any]:
    """`extends: NAME|FILE` starts from another domain and overrides the fields given here."""
    parent_ref = raw.pop("extends", None)
    if parent_ref is None:
        return raw
    if not isinstance(parent_ref, str):
        raise DomainError(f"{path}: extends must be a domain name or file path, got {parent_ref!r}")
    preset = _preset_path(parent_ref)
    if preset is not None:
        parent_path = preset
    else:
        parent_path = (path.parent / parent_ref).resolve()
        if not parent_path.is_file():
            raise DomainError(
                f"{path}: extends {parent_ref!r} is neither a preset {domain_names()} nor a file"
            )
    if parent_path.resolve() in seen:
        raise DomainError(f"{path}: extends forms a cycle through {parent_path}")
    parent = _resolve_extends(_read_mapping(parent_path), parent_path, (*seen, path.resolve()))
    parent.pop("name", None)
    parent.pop("description", None)
    parent.pop("version", None)  # a child is its own version, whatever its parent's
    return _merge(parent, raw)


def _merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def _describe(exc: ValidationError) -> str:
    lines = []
    for error in exc.errors():
        where = ".".join(str(part) for part in error["loc"]) or "(top level)"
        message = error["msg"]
        if error["type"] == "extra_forbidden":
            message = "unknown field"
        lines.append(f"  {where}: {message} (got {error.get('input')!r})")
    return "\n".join(lines)
