"""`expres data import` on a LeRobotDataset v3 that LeRobot 0.4.4 itself wrote (tests/data/lerobot_fixture,
made by tests/interop/make_fixture.py), without LeRobot installed: what is read equals what was
recorded, imports land in the memory (and resume), and broken or unmappable datasets post nothing."""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from fastapi.testclient import TestClient

from expres.clients.cli import main as expres_main
from expres.clients.data import DatasetError, DatasetMapping, LeRobotDataset, import_lerobot
from expres.clients.data.lerobot import encode_video
from expres.clients.data.transfer import Importer, episode_id_of
from expres.clients.sdk import ExpresClient, MemoryClient
from expres.clients.sdk.testing import in_process_client
from expres.services.policy.embedded import EmbeddedPolicy, load_policy
from tests.support.policy import make_tiny_checkpoint
from tests.support.services import in_process_apps

HERE = Path(__file__).resolve().parent
FIXTURE = HERE / "lerobot_fixture"
EXPECTED = np.load(HERE / "lerobot_fixture_expected.npz")
CAMERA = "observation.images.front"
# The tiny test policy takes 5 state values; the fixture's state has the simulator's 18.
FIVE_STATES = {"state": {"columns": [0, 1, 2, 3, 4]}}


@pytest.fixture(scope="module")
def policy(tmp_path_factory: pytest.TempPathFactory) -> EmbeddedPolicy:
    return load_policy(make_tiny_checkpoint(tmp_path_factory.mktemp("policy") / "tiny"))


@pytest.fixture
def services(tmp_path: Path, policy: EmbeddedPolicy) -> Iterator[dict[str, Any]]:
    memory_app, inference_app = in_process_apps(tmp_path, policy)
    with TestClient(memory_app) as memory, TestClient(inference_app) as inference:
        yield {
            "robot": ExpresClient(http_client=in_process_client(inference)),
            "memory": MemoryClient(http_client=in_process_client(memory)),
        }


def stored(memory: MemoryClient) -> list[Any]:
    return list(memory.iter_experiences(limit=500))


def copy_fixture(tmp_path: Path) -> Path:
    target = tmp_path / "dataset"
    shutil.copytree(FIXTURE, target)
    return target


def test_the_reader_gives_what_was_recorded() -> None:
    dataset = LeRobotDataset(FIXTURE)
    assert dataset.camera_keys == [CAMERA]
    assert dataset.fps == 10
    assert list(dataset.episodes) == [0, 1]
    for index in dataset.episodes:
        episode = dataset.read_episode(index, [CAMERA], ["action", "observation.state"])
        np.testing.assert_array_equal(
            episode.columns["action"].astype(np.float32), EXPECTED[f"actions_{index}"]
        )
        np.testing.assert_array_equal(
            episode.columns["observation.state"].astype(np.float32), EXPECTED[f"states_{index}"]
        )
        assert set(episode.tasks) == {str(EXPECTED[f"task_{index}"])}
        frames = episode.frames[CAMERA].astype(np.int16)
        assert frames.shape == (len(EXPECTED[f"actions_{index}"]), 64, 64, 3)
        # AV1 is lossy; the decoded frame at each recorded step is the closest one to the recording
        # (a decoder off by a frame would match a neighbour better).
        for recorded, step in zip(EXPECTED[f"frames_{index}"], EXPECTED[f"frame_steps_{index}"], strict=True):
            errors = np.abs(frames - recorded.astype(np.int16)).mean(axis=(1, 2, 3))
            assert errors[step] < 6.0, errors[step]
            assert int(np.argmin(errors)) == step


def test_an_import_stores_every_episode_once_and_resumes(services: dict[str, Any]) -> None:
    robot, memory = services["robot"], services["memory"]
    mapping = DatasetMapping.load(None, **FIVE_STATES)
    first = import_lerobot(robot, FIXTURE, site="kitchen-2", mapping=mapping, episodes="1")
    assert first.posted == [1] and first.skipped == []
    # Interrupted after episode 1: the next import skips it and posts the rest.
    second = import_lerobot(robot, FIXTURE, site="kitchen-2", mapping=mapping)
    assert second.posted == [0] and second.skipped == [1]
    again = import_lerobot(robot, FIXTURE, site="kitchen-2", mapping=mapping)
    assert again.posted == [] and again.skipped == [0, 1]
    items = stored(memory)
    total = sum(len(EXPECTED[f"actions_{i}"]) for i in (0, 1))
    assert len(items) == total == first.experiences + second.experiences
    by_episode: dict[str, list[Any]] = {}
    for item in items:
        by_episode.setdefault(item.episode_id, []).append(item)
    assert set(by_episode) == {episode_id_of("lerobot_fixture", i) for i in (0, 1)}
    for index in (0, 1):
        rows = sorted(by_episode[episode_id_of("lerobot_fixture", index)], key=lambda e: e.step_index)
        assert {r.domain for r in rows} == {"kitchen-2"}
        assert {r.source for r in rows} == {"demonstration"}
        # The simulator's own task names, found by instruction.
        assert {r.task for r in rows} == {"knock_over_can" if index == 0 else "place_mug_in_bowl"}
        assert [r.step_index for r in rows] == list(range(len(EXPECTED[f"actions_{index}"])))
        assert np.allclose(rows[0].state, EXPECTED[f"states_{index}"][0][:5], atol=1e-6)


def test_frame_every_and_task_map_shape_what_is_posted(services: dict[str, Any]) -> None:
    mapping = DatasetMapping.load(
        None, frame_every=4, task_map={"knock over the pringles can": "tip_can"}, **FIVE_STATES
    )
    report = import_lerobot(services["robot"], FIXTURE, mapping=mapping, dataset_id="teleop-day-1")
    items = stored(services["memory"])
    lengths = [len(EXPECTED[f"actions_{i}"]) for i in (0, 1)]
    assert report.experiences == len(items) == sum(len(range(0, n, 4)) for n in lengths)
    assert {i.task for i in items} == {"tip_can", "place_mug_in_bowl"}
    assert {i.episode_id.split(":")[1] for i in items} == {"teleop-day-1"}


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"camera": "observation.images.wrist"}, "camera 'observation.images.wrist' is not a feature"),
        ({"action": {"feature": "action.joints"}}, "action feature 'action.joints' is not in the dataset"),
        ({"action": {"columns": [0, 1, 2, 3, 4, 5, 9]}}, "index 9 is outside 0..6"),
        ({}, "gives 18 state values; the serving policy takes 5"),
    ],
)
def test_an_unmappable_dataset_is_refused_before_anything_is_posted(
    services: dict[str, Any], overrides: dict[str, Any], message: str
) -> None:
    with pytest.raises(DatasetError, match=message.replace("(", r"\(").replace(".", r"\.")):
        import_lerobot(services["robot"], FIXTURE, mapping=DatasetMapping.load(None, **overrides))
    assert stored(services["memory"]) == []


def rewrite_info(root: Path, change: Any) -> None:
    info = json.loads((root / "meta/info.json").read_text())
    change(info)
    (root / "meta/info.json").write_text(json.dumps(info))


def drop_a_row(root: Path) -> None:
    path = root / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    pq.write_table(pa.concat_tables([table.slice(0, 20), table.slice(21)]), path)


def truncate_video(root: Path) -> None:
    path = root / f"videos/{CAMERA}/chunk-000/file-000.mp4"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])


def short_video(root: Path) -> None:
    """A well-formed video that ends 6 frames early: the last episode's segment lacks them."""
    dataset = LeRobotDataset(root)
    frames = np.concatenate([dataset.read_episode(i, [CAMERA], []).frames[CAMERA] for i in (0, 1)])
    encode_video(frames[:-6], root / f"videos/{CAMERA}/chunk-000/file-000.mp4", fps=10)


def wrong_action_shape(root: Path) -> None:
    rewrite_info(root, lambda info: info["features"]["action"].update(shape=[6]))


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (drop_a_row, "episode 1: file-000.parquet has 23 rows, its metadata says 24 frames"),
        (truncate_video, "does not decode, truncated or damaged?"),
        (
            short_video,
            "episode 1: file-000.mp4 (observation.images.front) gives 18 of the episode's 24 frames",
        ),
        (wrong_action_shape, "feature 'action' has shape [6]; expected [7]"),
        (lambda root: (root / "meta/tasks.parquet").unlink(), "no meta/tasks.parquet"),
        (
            lambda root: rewrite_info(root, lambda info: info.update(codebase_version="v2.1")),
            "takes v3 datasets",
        ),
    ],
)
def test_a_broken_dataset_is_refused_with_nothing_half_imported(
    services: dict[str, Any], tmp_path: Path, damage: Any, message: str
) -> None:
    root = copy_fixture(tmp_path)
    damage(root)
    with pytest.raises(DatasetError) as refused:
        import_lerobot(services["robot"], root, mapping=DatasetMapping.load(None, **FIVE_STATES))
    assert message in str(refused.value)
    # Episode 0 is intact, but nothing of the dataset was posted.
    assert stored(services["memory"]) == []


def test_absolute_targets_become_the_projects_relative_commands() -> None:
    mapping = DatasetMapping.load(
        None,
        action={
            "absolute": True,
            "state_columns": [0, 1, 2, 7, 8, 9],
            "scale": [1, 1, 1, 1, 1, 1, -2],
            "offset": [0] * 6 + [1],
        },
        state={"feature": None},
    )
    importer = Importer(FIXTURE, mapping, state_dim=5)
    episode = importer.mapped(0)
    states, actions = EXPECTED["states_0"], EXPECTED["actions_0"]
    expected = actions.copy()
    expected[:, :6] -= states[:, [0, 1, 2, 7, 8, 9]]
    expected[:, 6] = actions[:, 6] * -2 + 1
    np.testing.assert_allclose(episode.actions, expected, rtol=1e-6, atol=1e-6)
    assert episode.states is None


def test_frames_are_resized_to_the_policys_input_before_they_are_sent() -> None:
    from expres.services.inference.images import resize

    importer = Importer(FIXTURE, DatasetMapping(), state_dim=0)
    full = importer.mapped(1).frames
    importer.frame_size = 24
    small = importer.mapped(1).frames
    assert full.shape[1:] == (64, 64, 3) and small.shape == (len(full), 24, 24, 3)
    # The very pixels the service would have made of the full frame.
    np.testing.assert_array_equal(small[3], resize(full[3], 24))


def test_the_command_refuses_an_unmappable_dataset_before_it_calls_the_service(
    capsys: pytest.CaptureFixture[str],
) -> None:
    # Nothing listens on port 9: the dataset is refused before any call is made.
    assert (
        expres_main(["data", "import", str(FIXTURE), "--camera", "nope", "--url", "http://127.0.0.1:9"]) == 2
    )
    assert "camera 'nope' is not a feature" in capsys.readouterr().err
