"""LeRobot datasets into the memory (as demonstrations, through the inference service) and the
simulator's episodes out as LeRobot datasets.

    from expres.clients.data import import_lerobot
    with ExpresClient("http://robot-host:8000") as client:
        report = import_lerobot(client, "datasets/my_teleop", site="kitchen-2")

Import is checked before it posts: every selected episode is read and mapped first (rows, frames,
shapes, values), so a dataset that cannot be mapped, or a truncated one, posts nothing. Each episode is
one demonstration with the id `lerobot:<dataset>:<episode index>`; the service stores an episode once,
so a second import of the same dataset (an interrupted one) skips what is stored and posts the rest.
"""

from __future__ import annotations

import re
import sys
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from expres.clients.data.lerobot import (
    DatasetError,
    Episode,
    LeRobotDataset,
    LeRobotWriter,
    iter_episode_indices,
)
from expres.clients.data.mapping import DatasetMapping, ResolvedMapping
from expres.schemas.inference import MAX_DEMO_FRAMES
from expres.schemas.memory import ACTION_COLUMNS

ACTION_NAMES = [name.strip() for name in ACTION_COLUMNS.split(",")]
CAMERA_KEY = "observation.images.front"  # the simulator's third-person camera, as LeRobot names cameras
EPISODE_ID_PREFIX = "lerobot"
CHUNK_EPISODES = 8  # episodes read, mapped and held in memory at once while posting


@dataclass
class ImportReport:
    dataset: str
    site: str | None
    posted: list[int] = field(default_factory=list)  # episode indices stored by this import
    skipped: list[int] = field(default_factory=list)  # already stored (an earlier import)
    experiences: int = 0
    adaptation_job_ids: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass(frozen=True)
class MappedEpisode:
    index: int
    episode_id: str
    instruction: str
    task: str
    frames: np.ndarray  # (F, H, W, 3) uint8, the frames posted
    step_indices: list[int]
    actions: np.ndarray  # (T, 7)
    states: np.ndarray | None  # (F, D)


def dataset_id_of(root: Path, given: str | None = None) -> str:
    """The dataset's part of its episode ids: `given`, else the folder's name, made id-safe."""
    text = given if given is not None else root.resolve().name
    safe = re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-.")[:120]
    if not safe:
        raise DatasetError(f"--dataset-id: {text!r} leaves no usable characters ([A-Za-z0-9._-])")
    return safe


def episode_id_of(dataset_id: str, index: int) -> str:
    return f"{EPISODE_ID_PREFIX}:{dataset_id}:{index:06d}"


class Importer:
    """One dataset, its mapping resolved against it and against the serving policy."""

    def __init__(
        self,
        root: str | Path,
        mapping: DatasetMapping | None = None,
        dataset_id: str | None = None,
        state_dim: int | None = None,
        known_tasks: dict[str, str] | None = None,  # instruction -> the project's task name
    ) -> None:
        self.dataset = LeRobotDataset(root)
        self.mapping = ResolvedMapping(mapping or DatasetMapping(), self.dataset, state_dim)
        self.dataset_id = dataset_id_of(self.dataset.root, dataset_id)
        self.known_tasks = known_tasks if known_tasks is not None else _simulator_tasks()
        self.frame_size: int | None = None  # frames are resized to it when set (the policy's input)

    def mapped(self, index: int) -> MappedEpisode:
        episode = self.dataset.read_episode(index, [self.mapping.camera], self.mapping.columns)
        return self._map(episode)

    def _map(self, episode: Episode) -> MappedEpisode:
        index = episode.meta.index
        instructions = sorted(set(episode.tasks))
        if len(instructions) != 1:
            raise DatasetError(
                f"episode {index}: {len(instructions)} tasks {instructions}; one per episode expected"
            )
        instruction = instructions[0]
        if not instruction.strip():
            raise DatasetError(f"episode {index}: its task string is empty (the policy needs an instruction)")
        actions = self.mapping.actions(episode.columns)
        states = self.mapping.states(episode.columns)
        every = self.mapping.mapping.frame_every
        steps = list(range(0, episode.length, every))
        if len(steps) > MAX_DEMO_FRAMES:
            raise DatasetError(
                f"episode {index}: {len(steps)} frames to post, a demonstration takes at most {MAX_DEMO_FRAMES}; "
                f"post every Nth with --frame-every {-(-len(steps) * every // MAX_DEMO_FRAMES)}"
            )
        return MappedEpisode(
            index=index,
            episode_id=episode_id_of(self.dataset_id, index),
            instruction=instruction,
            task=self.mapping.task_name(instruction, self.known_tasks),
            frames=_resized(episode.frames[self.mapping.camera][steps], self.frame_size),
            step_indices=steps,
            actions=actions,
            states=None if states is None else states[steps],
        )

    def check(self, indices: Sequence[int], progress: Callable[[int], None] | None = None) -> None:
        """Reads and maps every selected episode, keeping nothing: raises before anything is posted."""
        for index in indices:
            self.mapped(index)
            if progress is not None:
                progress(1)

    def chunks(self, indices: Sequence[int], size: int = CHUNK_EPISODES) -> Iterator[list[MappedEpisode]]:
        for start in range(0, len(indices), size):
            yield [self.mapped(index) for index in indices[start : start + size]]


def import_lerobot(
    client: Any,
    root: str | Path,
    site: str | None = None,
    mapping: DatasetMapping | None = None,
    episodes: str | None = None,
    dataset_id: str | None = None,
    check_only: bool = False,
    progress: bool = False,
) -> ImportReport:
    """Posts a LeRobotDataset v3's episodes as demonstrations of `site` (the domain they were recorded
    in; None: the service's default) through `client`, an `ExpresClient` of the inference service."""
    from expres.clients.sdk import Conflict

    importer = Importer(root, mapping, dataset_id)  # the dataset and mapping, before any call
    served = _served_policy(client)
    importer.mapping.check_state_dim(None if served is None else served.state_dim)
    # The service resizes every frame to the policy's input (PIL, bilinear); done here the same way, a
    # 480 x 640 camera's episode uploads a small fraction of its bytes.
    importer.frame_size = None if served is None else served.image_size
    indices = list(iter_episode_indices(importer.dataset, episodes))
    report = ImportReport(importer.dataset_id, site)
    with _bar(len(indices), "checking", progress) as tick:
        importer.check(indices, tick)
    if check_only:
        return report
    with _bar(len(indices), "importing", progress) as tick:
        for chunk in importer.chunks(indices):
            for episode in chunk:
                try:
                    answer = client.post_demonstration(
                        instruction=episode.instruction,
                        task=episode.task,
                        domain=site,
                        frames=list(episode.frames),
                        actions=episode.actions,
                        step_indices=episode.step_indices,
                        states=episode.states,
                        episode_id=episode.episode_id,
                    )
                except Conflict as exc:
                    if "already stored" not in str(exc.detail):
                        raise
                    report.skipped.append(episode.index)
                else:
                    report.posted.append(episode.index)
                    report.experiences += len(answer.experience_ids)
                    if answer.adaptation_job_id is not None:
                        report.adaptation_job_ids.append(answer.adaptation_job_id)
                tick(1)
    return report


def _served_policy(client: Any) -> Any:
    """The serving policy's `PolicyInfo` (state size, frame size); None when the client cannot ask."""
    policy_info = getattr(client, "policy_info", None)
    return None if policy_info is None else policy_info()


def _resized(frames: np.ndarray, size: int | None) -> np.ndarray:
    if size is None or frames.shape[1:3] == (size, size):
        return frames
    from PIL import Image

    return np.stack(
        [np.asarray(Image.fromarray(f).resize((size, size), Image.Resampling.BILINEAR)) for f in frames]
    )


def _simulator_tasks() -> dict[str, str]:
    try:
        from expres.clients.sim.tasks import TASKS
    except ImportError:  # a client install without the simulator: task names come from the mapping
        return {}
    return {task.instruction: name for name, task in TASKS.items()}


class _bar:
    """tqdm's bar on stderr when asked for and installed, else nothing."""

    def __init__(self, total: int, what: str, shown: bool) -> None:
        self.total, self.what, self.shown = total, what, shown
        self.bar: Any = None

    def __enter__(self) -> Callable[[int], None]:
        if self.shown:
            try:
                from tqdm import tqdm

                self.bar = tqdm(total=self.total, desc=self.what, unit="episode", file=sys.stderr)
            except ImportError:
                self.bar = None
        return self.bar.update if self.bar is not None else (lambda n: None)

    def __exit__(self, *exc: object) -> None:
        if self.bar is not None:
            self.bar.close()


# --- export --------------------------------------------------------------------------------------------
def rollout_writer(
    root: str | Path, image_size: int, images: str = "video", fps: int = 10, state_dim: int | None = None
) -> LeRobotWriter:
    """A writer for the simulator's episodes: its camera, its 18-value state, the 7-D action, and the
    episode's project task, domain and seed beside LeRobot's columns."""
    if state_dim is None:
        from expres.clients.sim.env import STATE_DIM, STATE_LAYOUT

        state_dim = STATE_DIM
        names = _state_names(STATE_LAYOUT)
    else:
        names = [f"state_{i}" for i in range(state_dim)]
    return LeRobotWriter(
        root,
        fps=fps,
        cameras={CAMERA_KEY: (image_size, image_size)},
        state_names=names,
        action_names=ACTION_NAMES,
        images="video" if images == "video" else "image",
        robot_type="franka_panda",
        episode_columns={
            "expres_task": "string",
            "domain": "string",
            "env_seed": "int64",
            "policy": "string",
            "episode_key": "string",  # a unit of an experiment (`expres experiment --keep-rollouts`)
        },
    )


def _state_names(layout: dict[str, slice]) -> list[str]:
    names: list[str] = []
    for part, span in layout.items():
        width = span.stop - span.start
        names.extend([part] if width == 1 else [f"{part}.{i}" for i in range(width)])
    return names


def record_expert(
    out: str | Path,
    tasks: Iterable[str],
    domain: Any,  # a preset name, a domain file or a DomainSpec
    episodes: int,
    seed: int = 0,
    image_size: int = 224,
    images: str = "video",
    only_successes: bool = True,
    progress: Callable[[str], Any] | None = None,
) -> dict[str, Any]:
    """The scripted expert's episodes of each task in `domain` (seeds seed, seed+1, ...) as a LeRobot
    dataset; failed tries are left out unless `only_successes` is off. Returns counts."""
    from expres.clients.sim import make_env, run_expert_episode

    writer = rollout_writer(out, image_size, images)
    counts: dict[str, dict[str, int]] = {}
    for task in tasks:
        env = make_env(task=task, domain=domain, image_size=image_size)
        kept = tried = 0
        try:
            env_seed = seed
            while kept < episodes and tried < episodes * 3:
                demo = run_expert_episode(task, domain, env_seed, image_size=image_size, env=env)
                tried += 1
                env_seed += 1
                if only_successes and not demo["success"]:
                    continue
                steps = len(demo["actions"])
                writer.add_episode(
                    {CAMERA_KEY: np.asarray(demo["images"][:steps], dtype=np.uint8)},
                    demo["actions"],
                    demo["instruction"],
                    states=demo["states"][:steps],
                    success=bool(demo["success"]),
                    expres_task=task,
                    domain=demo["domain"],
                    env_seed=env_seed - 1,
                    policy="expert",
                )
                kept += 1
        finally:
            env.close()
        counts[task] = {"episodes": kept, "tries": tried}
        if progress is not None:
            progress(f"{task:<22} {kept} episodes ({tried} tries)")
    writer.finish()
    return {
        "out": str(Path(out)),
        "domain": getattr(domain, "name", str(domain)),
        "tasks": counts,
        "episodes": len(writer),
    }
