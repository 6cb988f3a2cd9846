import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from expres.services.policy.checkpoint import CheckpointError, load_checkpoint
from tests.support.policy import TINY, make_tiny_checkpoint


def test_round_trip_preserves_weights_ids_and_statistics(tiny_checkpoint: Path):
    first = load_checkpoint(tiny_checkpoint)
    second = load_checkpoint(tiny_checkpoint)
    assert first.config == TINY
    assert first.encoder_id == second.encoder_id and first.encoder_id.startswith("fused-cnn-")
    for (name, a), (_, b) in zip(
        first.model.state_dict().items(), second.model.state_dict().items(), strict=True
    ):
        assert torch.equal(a, b), name
    config = json.loads((tiny_checkpoint / "config.json").read_text())
    assert config["provenance"]["data"] == "synthetic test"
    stored = load_file(str(tiny_checkpoint / "model.safetensors"))
    assert all(t.dtype == torch.float16 for t in stored.values())


def test_encoder_id_changes_with_encoder_weights_only(tmp_path: Path):
    a = load_checkpoint(make_tiny_checkpoint(tmp_path / "a", seed=0))
    b = load_checkpoint(make_tiny_checkpoint(tmp_path / "b", seed=1))
    assert a.encoder_id != b.encoder_id and a.checkpoint_id != b.checkpoint_id


def test_missing_directory_and_files(tmp_path: Path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="config.json is missing"):
        load_checkpoint(tmp_path / "empty")


def edit_config(directory: Path, **changes):
    path = directory / "config.json"
    config = json.loads(path.read_text())
    for dotted, value in changes.items():
        node = config
        *parents, leaf = dotted.split("__")
        for key in parents:
            node = node[key]
        if value is KeyError:
            del node[leaf]
        else:
            node[leaf] = value
    path.write_text(json.dumps(config))


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"format": "other"}, "format"),
        ({"format_version": 99}, "format_version"),
        ({"encoder_id": KeyError}, "encoder_id"),
        ({"architecture__trunk__d_model": 48}, "architecture expects"),
        ({"architecture__trunk__colour": 1}, r"unknown field\(s\) \['colour'\]"),
        ({"architecture__trunk__n_layers": "two"}, "n_layers must be an integer"),
        ({"architecture__trunk__n_heads": 3}, "divisible"),
        ({"action_stats__low": [0.0, 1.0]}, "action_stats.low must be a list of 7"),
        ({"state_stats": None}, "state_stats is required"),
        ({"execute_steps": 99}, "execute_steps"),
        ({"encoder_id": "fused-cnn-0000"}, "replaced or damaged"),
    ],
)
def test_validation_errors_name_the_problem(tiny_checkpoint: Path, changes, message):
    edit_config(tiny_checkpoint, **changes)
    with pytest.raises(CheckpointError, match=message):
        load_checkpoint(tiny_checkpoint)


def test_invalid_json_and_corrupt_weights(tiny_checkpoint: Path):
    (tiny_checkpoint / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="cannot read weights"):
        load_checkpoint(tiny_checkpoint)
    (tiny_checkpoint / "config.json").write_text("{")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_checkpoint(tiny_checkpoint)


def test_tampered_encoder_weights_are_refused(tiny_checkpoint: Path):
    path = tiny_checkpoint / "model.safetensors"
    tensors = load_file(str(path))
    name = next(k for k in tensors if k.startswith("encoder."))
    tensors[name] = tensors[name] + 1
    save_file(tensors, str(path))
    with pytest.raises(CheckpointError, match="replaced or damaged"):
        load_checkpoint(tiny_checkpoint)


def test_nan_weights_are_refused(tiny_checkpoint: Path):
    path = tiny_checkpoint / "model.safetensors"
    tensors = load_file(str(path))
    name = next(k for k in tensors if k.startswith("trunk."))
    tensors[name] = torch.full_like(tensors[name], float("nan"))
    save_file(tensors, str(path))
    with pytest.raises(CheckpointError, match="NaN"):
        load_checkpoint(tiny_checkpoint)
