from pathlib import Path

import numpy as np
import pytest
import torch

from expres.services.policy.embedded import EmbeddedPolicy
from expres.services.policy.lora import AdapterError


def logits(policy: EmbeddedPolicy, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    e = rng.normal(size=(3, policy.embed_dim)).astype(np.float32)
    with torch.inference_mode():
        out, _ = policy.trunk_forward(policy.checkpoint.model.trunk, e, ["stack the bowls"] * 3, None)
    return out.numpy()


def test_adapters_switch_without_reloading_the_base(tiny_policy: EmbeddedPolicy, two_adapters):
    base = logits(tiny_policy)
    tiny_policy.load_adapter("a", two_adapters[0])
    tiny_policy.load_adapter("b", two_adapters[1])
    assert tiny_policy.adapter_names == ["a", "b"]
    tiny_policy.load_adapter("eval", two_adapters[0])  # names PEFT could not take as attributes work too
    tiny_policy.load_adapter("job-7.v2", two_adapters[0])
    tiny_policy.delete_adapter("eval")
    tiny_policy.delete_adapter("job-7.v2")
    assert tiny_policy.active_adapter is None
    assert np.array_equal(logits(tiny_policy), base)  # loading does not activate
    tiny_policy.set_adapter("a")
    with_a = logits(tiny_policy)
    tiny_policy.set_adapter("b")
    with_b = logits(tiny_policy)
    assert not np.allclose(with_a, base, atol=1e-4) and not np.allclose(with_a, with_b, atol=1e-4)
    tiny_policy.set_adapter(None)
    assert np.allclose(logits(tiny_policy), base, atol=1e-6)
    tiny_policy.set_adapter("a")
    assert np.allclose(logits(tiny_policy), with_a, atol=1e-6)


def test_delete_active_and_last_adapter_returns_to_base(tiny_policy: EmbeddedPolicy, two_adapters):
    base = logits(tiny_policy)
    tiny_policy.load_adapter("a", two_adapters[0])
    tiny_policy.load_adapter("b", two_adapters[1])
    tiny_policy.set_adapter("b")
    tiny_policy.delete_adapter("b")
    assert tiny_policy.active_adapter is None and tiny_policy.adapter_names == ["a"]
    assert np.allclose(logits(tiny_policy), base, atol=1e-6)
    tiny_policy.delete_adapter("a")
    assert tiny_policy.adapter_names == []
    assert np.allclose(logits(tiny_policy), base, atol=1e-6)
    tiny_policy.load_adapter("a", two_adapters[0])  # the base can take adapters again
    tiny_policy.set_adapter("a")
    assert not np.allclose(logits(tiny_policy), base, atol=1e-4)


def test_unknown_names_list_the_valid_ones(tiny_policy: EmbeddedPolicy, two_adapters):
    tiny_policy.load_adapter("a", two_adapters[0])
    with pytest.raises(AdapterError, match=r"unknown adapter 'zzz'; loaded adapters: \['a'\]"):
        tiny_policy.set_adapter("zzz")
    with pytest.raises(AdapterError, match=r"\['a'\]"):
        tiny_policy.delete_adapter("zzz")
    with pytest.raises(AdapterError, match="already loaded"):
        tiny_policy.load_adapter("a", two_adapters[1])


def test_bad_adapter_directories_are_refused(tiny_policy: EmbeddedPolicy, two_adapters, tmp_path: Path):
    with pytest.raises(AdapterError, match="adapter_config.json is missing"):
        tiny_policy.load_adapter("x", tmp_path)
    metadata = two_adapters[0] / "expres_adapter.json"
    metadata.write_text(metadata.read_text().replace(tiny_policy.checkpoint_id, "expres-vla-other"))
    with pytest.raises(AdapterError, match="base_checkpoint_id"):
        tiny_policy.load_adapter("x", two_adapters[0])
    assert tiny_policy.adapter_names == []


def test_merged_and_unmerged_outputs_agree(tiny_policy: EmbeddedPolicy, two_adapters):
    from peft import PeftModel

    rng = np.random.default_rng(3)
    e = rng.normal(size=(4, tiny_policy.embed_dim)).astype(np.float32)
    unmerged = PeftModel.from_pretrained(tiny_policy.fresh_base_trunk(), str(two_adapters[0])).eval()
    merged = (
        PeftModel.from_pretrained(tiny_policy.fresh_base_trunk(), str(two_adapters[0]))
        .merge_and_unload()
        .eval()
    )
    base = tiny_policy.fresh_base_trunk().eval()
    with torch.inference_mode():
        a, ha = tiny_policy.trunk_forward(unmerged, e, ["stack the bowls"] * 4, None)
        b, hb = tiny_policy.trunk_forward(merged, e, ["stack the bowls"] * 4, None)
        c, _ = tiny_policy.trunk_forward(base, e, ["stack the bowls"] * 4, None)
    assert torch.allclose(a, b, atol=1e-4) and torch.allclose(ha, hb, atol=1e-4)
    assert not torch.allclose(a, c, atol=1e-3)  # the adapter really changes the model
