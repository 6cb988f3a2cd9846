"""AdaptationConfig: each bound at its edge, errors naming the setting, overrides, step counts."""

from __future__ import annotations

import dataclasses
import re
from typing import Any

import pytest

from expres.services.policy.adaptation import METHODS, AdaptationConfig


def _message(name: str, rule: str, value: Any) -> str:
    return "^" + re.escape(f"{name} must be {rule}, got {value!r}") + "$"


_INVALID = [
    ({"method": "magic"}, "^" + re.escape(f"method must be one of {list(METHODS)}, got 'magic'") + "$"),
    *[
        ({name: value}, _message(name, "an integer >= 1", value))
        for name in ("epochs", "grad_accumulation", "lora_rank", "lora_alpha")
        for value in (0, 2.0)
    ],
    *[
        ({"steps": value}, _message("steps", "an integer in [1, 1000000] or null", value))
        for value in (0, 1_000_001, 2.0)
    ],
    *[({"warmup_steps": value}, _message("warmup_steps", "an integer >= 0", value)) for value in (-1, 1.0)],
    *[({name: 0.0}, _message(name, "> 0", 0.0)) for name in ("learning_rate", "grad_clip_inf")],
    *[({name: -1e-9}, _message(name, ">= 0", -1e-9)) for name in ("weight_decay", "contrastive_weight")],
    *[
        ({"replay_weight": value}, _message("replay_weight", "in [0, 100] or null", value))
        for value in (-0.01, 100.5)
    ],
    *[
        ({"replay_distill": value}, _message("replay_distill", "in [0, 100]", value))
        for value in (-0.01, 100.5)
    ],
    *[({"demo_weight": value}, _message("demo_weight", "in (0, 100]", value)) for value in (0.0, 100.5)],
    *[
        ({name: value}, _message(name, f"in [0, {limit}]", value))
        for name, limit in (("embedding_noise", 2), ("state_noise", 10), ("label_sigma", 64))
        for value in (-0.01, limit + 0.5)
    ],
    *[
        ({"late_step_weight": value}, _message("late_step_weight", "in [0, 1]", value))
        for value in (-0.01, 1.01)
    ],
    ({"target_modules": ()}, r"^target_modules must name at least one module \(e\.g\. q_proj, v_proj\)$"),
    ({"margin": -0.5}, r"^THCL margin \(alpha\) must be >= 0, got -0.5$"),
    ({"temperature": 0.0}, r"^THCL temperature \(tau\) must be > 0, got 0.0$"),
]


@pytest.mark.parametrize(("settings", "message"), _INVALID)
def test_config_rejects_each_first_invalid_value_naming_the_setting(settings: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        AdaptationConfig(**settings)


@pytest.mark.parametrize(
    "settings",
    [
        *[{"method": method} for method in METHODS],
        *[{name: 1} for name in ("epochs", "grad_accumulation", "lora_rank", "lora_alpha")],
        {"steps": None},
        {"steps": 1},
        {"steps": 1_000_000},
        {"warmup_steps": 0},
        *[{name: value} for name in ("learning_rate", "grad_clip_inf") for value in (1e-9, 0.5)],
        *[{name: value} for name in ("weight_decay", "contrastive_weight") for value in (0.0, 0.5)],
        *[{"replay_weight": value} for value in (None, 0.0, 0.5, 100.0)],
        *[{"replay_distill": value} for value in (0.0, 0.5, 100.0)],
        *[{"demo_weight": value} for value in (1e-9, 1.0, 100.0)],
        *[
            {name: value}
            for name, limit in (("embedding_noise", 2.0), ("state_noise", 10.0), ("label_sigma", 64.0))
            for value in (0.0, limit)
        ],
        *[{"late_step_weight": value} for value in (0.0, 1.0)],
        {"target_modules": ("q_proj",)},
        {"margin": 0.0, "temperature": 1e-6},
    ],
)
def test_config_accepts_each_last_valid_value(settings: dict) -> None:
    config = AdaptationConfig(**settings)
    assert all(getattr(config, name) == value for name, value in settings.items())


def test_with_overrides_applies_known_settings_and_lists_the_valid_ones() -> None:
    base = AdaptationConfig()
    config = base.with_overrides({"learning_rate": 0.01, "target_modules": ["q_proj"]})
    assert config.learning_rate == 0.01 and config.target_modules == ("q_proj",)
    assert base.learning_rate == 2e-5 and base.target_modules == ("q_proj", "v_proj")
    assert base.with_overrides({"epochs": 3}) == dataclasses.replace(base, epochs=3)
    assert base.with_overrides({}) == base
    valid = sorted(f.name for f in dataclasses.fields(AdaptationConfig))
    message = "^" + re.escape(f"unknown adaptation setting(s) ['lr', 'zeta']; valid: {valid}") + "$"
    with pytest.raises(ValueError, match=message):
        base.with_overrides({"zeta": 1, "lr": 1.0, "epochs": 1})


def test_optimizer_steps_and_to_dict() -> None:
    assert AdaptationConfig(epochs=3, grad_accumulation=4).optimizer_steps(5) == 4  # ceil(15 / 4)
    assert AdaptationConfig(epochs=3, grad_accumulation=4).optimizer_steps(4) == 3
    assert AdaptationConfig(steps=7, epochs=3, grad_accumulation=4).optimizer_steps(5) == 7
    config = AdaptationConfig(steps=7)
    assert config.to_dict() == dataclasses.asdict(config) and config.to_dict()["steps"] == 7
