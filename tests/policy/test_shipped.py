"""The shipped checkpoint: it loads, acts and fits the size budget."""

import numpy as np

from expres.services.policy.checkpoint import default_checkpoint_dir, read_checkpoint_config
from expres.services.policy.embedded import load_policy


def test_shipped_checkpoint_loads_acts_and_fits_the_size_budget():
    directory = default_checkpoint_dir()
    assert (directory / "model.safetensors").stat().st_size <= 25 * 1024 * 1024
    policy = load_policy()
    assert policy.embed_dim == 1024 and policy.action_dim == 7 and policy.chunk_size == 8
    assert policy.encoder_id == read_checkpoint_config(directory)["encoder_id"]
    image = np.random.default_rng(0).integers(0, 256, size=(224, 224, 3), dtype=np.uint8)
    state = np.zeros(policy.state_dim, np.float32)
    chunk = policy.infer({"image": image, "instruction": "stack all the bowls", "state": state})
    assert chunk.shape == (8, 7) and np.all(np.isfinite(chunk))
    assert set(np.unique(chunk[:, 6])) <= {-1.0, 1.0}
