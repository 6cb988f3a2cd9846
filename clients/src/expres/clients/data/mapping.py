"""How a dataset's features become the project's demonstration: camera, task, action and state.

The project's conventions (schemas.memory): an action is 7 values, `dx, dy, dz, droll, dpitch, dyaw,
gripper`, a relative end-effector command (metres and radians per control step, base frame), the
gripper in [-1 open, +1 closed]; the state, when posted, is what the serving policy was trained with
(the shipped one: the simulator's 18 values, clients/src/expres/clients/sim/env.py STATE_LAYOUT).

A mapping is a JSON file (`expres data import --mapping FILE`) or the defaults plus the command's
flags. Every check runs on the dataset's metadata before anything is posted.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from expres.clients.data.lerobot import DatasetError, Feature, LeRobotDataset
from expres.schemas.memory import ACTION_COLUMNS, ACTION_DIM

TASK_NAME_LIMIT = 200


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ActionMapping(_Strict):
    """dataset action -> the project's 7 values: pick `columns`, then `value * scale + offset`; with
    `absolute`, the picked values are end-effector targets and the command is target - state."""

    feature: str = Field("action", description="The dataset's action feature.")
    columns: list[int] | None = Field(
        None,
        description="Which of the feature's values are dx, dy, dz, droll, dpitch, dyaw, gripper, in that "
        "order; default: all of them when there are 7.",
    )
    scale: list[float] | None = Field(
        None,
        description="Per mapped value; default 1 (for example -2 to "
        "turn a gripper in [0 closed, 1 open] into [-1 open, +1 closed] "
        "with offset 1).",
    )
    offset: list[float] | None = Field(
        None, description="Per mapped value, added after the scale; default 0."
    )
    absolute: bool = Field(
        False,
        description="The picked values (but the gripper) are absolute end-effector targets: the command "
        "is the target minus `state_columns` of the state at the same frame.",
    )
    state_columns: list[int] | None = Field(
        None, description="With `absolute`: the 6 state values (x, y, z, roll, pitch, yaw) targets are from."
    )
    state_feature: str = Field(
        "observation.state", description="With `absolute`: the state feature those values are in."
    )

    @model_validator(mode="after")
    def _lengths(self) -> ActionMapping:
        for name in ("columns", "scale", "offset"):
            values = getattr(self, name)
            if values is not None and len(values) != ACTION_DIM:
                raise ValueError(
                    f"action.{name}: expected {ACTION_DIM} values ({ACTION_COLUMNS}), got {len(values)}"
                )
        if self.absolute and (self.state_columns is None or len(self.state_columns) != 6):
            raise ValueError("action.state_columns: `absolute` needs the 6 state values the targets are from")
        return self


class StateMapping(_Strict):
    feature: str | None = Field(
        "observation.state", description="The dataset's state feature; null: post no states."
    )
    columns: list[int] | None = Field(None, description="Which of its values, in order; default: all.")


class DatasetMapping(_Strict):
    camera: str | None = Field(None, description="The camera feature; default: the dataset's only one.")
    task_map: dict[str, str] = Field(
        default_factory=dict,
        description="Dataset task string -> the project's task name. Unmapped: the project task whose "
        "instruction it is, else the string itself made a name (lowercase, `_` for other characters).",
    )
    action: ActionMapping = Field(default_factory=ActionMapping)
    state: StateMapping = Field(default_factory=StateMapping)
    frame_every: int = Field(
        1, ge=1, description="Post the frames (and states) of every Nth step; every action is posted."
    )

    @classmethod
    def load(cls, path: str | Path | None, **overrides: Any) -> DatasetMapping:
        data: dict[str, Any] = {}
        if path is not None:
            try:
                data = json.loads(Path(path).read_text())
            except (OSError, ValueError) as exc:
                raise DatasetError(f"--mapping {path}: not readable JSON ({exc})") from exc
        data.update({k: v for k, v in overrides.items() if v is not None})
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(str(p) for p in first["loc"])
            raise DatasetError(f"mapping: {where}: {first['msg']}") from exc


class ResolvedMapping:
    """A mapping checked against one dataset's features: what to read and how to convert it."""

    def __init__(self, mapping: DatasetMapping, dataset: LeRobotDataset, state_dim: int | None) -> None:
        self.mapping = mapping
        self.camera = self._camera(mapping, dataset)
        action = _feature(dataset, mapping.action.feature, "action")
        width = _width(action)
        columns = mapping.action.columns
        if columns is None:
            if width != ACTION_DIM:
                raise DatasetError(
                    f"feature {action.name!r} has shape {list(action.shape)}; expected [{ACTION_DIM}] "
                    f"({ACTION_COLUMNS}), or a mapping whose action.columns picks {ACTION_DIM} of its values"
                )
            columns = list(range(ACTION_DIM))
        _check_columns(
            columns, width, f"action.columns (feature {action.name!r}, shape {list(action.shape)})"
        )
        self.action_columns = columns
        self.scale = np.asarray(mapping.action.scale or [1.0] * ACTION_DIM, dtype=np.float32)
        self.offset = np.asarray(mapping.action.offset or [0.0] * ACTION_DIM, dtype=np.float32)
        self.state_feature: str | None = None
        self.state_columns: list[int] = []
        if mapping.state.feature is not None and mapping.state.feature in dataset.features:
            state = dataset.features[mapping.state.feature]
            columns = mapping.state.columns or list(range(_width(state)))
            _check_columns(columns, _width(state), f"state.columns (feature {state.name!r})")
            self.state_feature, self.state_columns = state.name, columns
        elif mapping.state.feature is not None and mapping.state.feature != "observation.state":
            raise DatasetError(f"state.feature {mapping.state.feature!r} is not a feature of the dataset")
        if mapping.action.absolute:
            pose = _feature(dataset, mapping.action.state_feature, "action.state_feature")
            _check_columns(mapping.action.state_columns or [], _width(pose), "action.state_columns")
        self.check_state_dim(state_dim)

    def check_state_dim(self, state_dim: int | None) -> None:
        """`state_dim`: the serving policy's state size (0: it takes none; None: unknown)."""
        if self.state_feature is None or not state_dim:
            return
        if len(self.state_columns) != state_dim:
            raise DatasetError(
                f"feature {self.state_feature!r} gives {len(self.state_columns)} state values; the serving "
                f"policy takes {state_dim}: pick them with state.columns, or post none (state.feature null)"
            )

    @staticmethod
    def _camera(mapping: DatasetMapping, dataset: LeRobotDataset) -> str:
        cameras = dataset.camera_keys
        if mapping.camera is not None:
            if mapping.camera not in dataset.features:
                raise DatasetError(
                    f"camera {mapping.camera!r} is not a feature of the dataset; cameras: {cameras}"
                )
            if not dataset.features[mapping.camera].is_camera:
                feature = dataset.features[mapping.camera]
                raise DatasetError(
                    f"camera {mapping.camera!r} has dtype {feature.dtype!r}; expected video or image"
                )
            return mapping.camera
        if len(cameras) == 1:
            return cameras[0]
        if not cameras:
            raise DatasetError(
                "the dataset has no camera feature (dtype video or image); the policy needs frames"
            )
        raise DatasetError(f"the dataset has {len(cameras)} cameras {cameras}: choose one with --camera")

    @property
    def columns(self) -> list[str]:
        names = [self.mapping.action.feature]
        if self.state_feature is not None:
            names.append(self.state_feature)
        if self.mapping.action.absolute and self.mapping.action.state_feature not in names:
            names.append(self.mapping.action.state_feature)
        return names

    def actions(self, columns: dict[str, np.ndarray]) -> np.ndarray:
        raw = np.asarray(columns[self.mapping.action.feature], dtype=np.float32).reshape(
            len(columns["frame_index"]), -1
        )
        picked = raw[:, self.action_columns]
        if self.mapping.action.absolute:
            state = np.asarray(columns[self.mapping.action.state_feature], dtype=np.float32).reshape(
                len(raw), -1
            )
            picked = picked.copy()
            picked[:, :6] -= state[:, self.mapping.action.state_columns or []]
        actions = picked * self.scale + self.offset
        if not np.all(np.isfinite(actions)):
            raise DatasetError(
                f"feature {self.mapping.action.feature!r}: non-finite values after the mapping"
            )
        return actions

    def states(self, columns: dict[str, np.ndarray]) -> np.ndarray | None:
        if self.state_feature is None:
            return None
        raw = np.asarray(columns[self.state_feature], dtype=np.float32).reshape(
            len(columns["frame_index"]), -1
        )
        return raw[:, self.state_columns]

    def task_name(self, task: str, known: dict[str, str]) -> str:
        """`known`: the project's instruction -> task name."""
        if task in self.mapping.task_map:
            return self.mapping.task_map[task]
        if task in known:
            return known[task]
        name = re.sub(r"[^a-z0-9]+", "_", task.lower()).strip("_")[:TASK_NAME_LIMIT]
        return name or "task"


def _feature(dataset: LeRobotDataset, name: str, role: str) -> Feature:
    if name not in dataset.features:
        numeric = [n for n, f in dataset.features.items() if not f.is_camera]
        raise DatasetError(f"{role} feature {name!r} is not in the dataset; its features: {numeric}")
    return dataset.features[name]


def _width(feature: Feature) -> int:
    if len(feature.shape) != 1:
        raise DatasetError(
            f"feature {feature.name!r} has shape {list(feature.shape)}; expected one dimension"
        )
    return feature.shape[0]


def _check_columns(columns: list[int], width: int, what: str) -> None:
    bad = [c for c in columns if not 0 <= c < width]
    if bad:
        raise DatasetError(f"{what}: index {bad[0]} is outside 0..{width - 1}")
