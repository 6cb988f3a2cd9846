"""Where a job's hyper-parameters come from: paper preset, checkpoint defaults, deployment, job."""

from __future__ import annotations

import pytest

from expres.schemas.jobs import AdaptationSpec
from expres.services.policy.adaptation import AdaptationConfig
from expres.services.policy.job_config import TrainerKnobs, job_config

TUNED = {"steps": 40, "learning_rate": 1e-3, "n_replay": 2, "failure_anchors": False}


def test_paper_preset_ignores_the_checkpoints_defaults() -> None:
    paper = job_config(AdaptationSpec(preset="paper"), policy_defaults=TUNED)
    assert paper.adaptation == AdaptationConfig()  # the dataclass defaults are the paper's recipe
    assert paper.knobs == TrainerKnobs()
    assert paper.adaptation.learning_rate == 2e-5 and paper.adaptation.epochs == 2
    assert paper.adaptation.target_modules == ("q_proj", "v_proj") and paper.adaptation.lora_rank == 32


def test_default_preset_layers_checkpoint_then_deployment_then_job() -> None:
    spec = AdaptationSpec(method="no_replay", overrides={"steps": 7})
    config = job_config(spec, deployment={"steps": 5, "n_replay": 1}, policy_defaults=TUNED)
    assert config.method == "no_replay"
    assert config.adaptation.steps == 7  # the job wins
    assert config.knobs.n_replay == 1  # then the deployment
    assert config.adaptation.learning_rate == 1e-3 and config.knobs.failure_anchors is False  # checkpoint
    assert config.adaptation.optimizer_steps(1000) == 7


def test_bad_checkpoint_defaults_are_named() -> None:
    with pytest.raises(ValueError, match="checkpoint's adaptation_defaults"):
        job_config(AdaptationSpec(), policy_defaults={"learning_rat": 1e-3})
    with pytest.raises(ValueError, match="steps"):
        job_config(AdaptationSpec(), policy_defaults={"steps": 0})


def test_epochs_or_steps_set_the_schedule() -> None:
    assert AdaptationConfig().optimizer_steps(100) == 25  # 2 epochs x 100 batches / 8
    assert AdaptationConfig(steps=300).optimizer_steps(100) == 300
    with pytest.raises(ValueError, match="warmup_steps"):
        AdaptationConfig(warmup_steps=-1)
