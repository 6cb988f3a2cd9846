"""The adaptation trigger: its rule, validation at the bounds, defaults, its state and state file."""

from __future__ import annotations

import json

import pytest

from expres.services.inference.trigger import AdaptationTrigger


def test_trigger_rule():
    trigger = AdaptationTrigger(window=10, threshold=0.8)
    for success in [True] * 8 + [False]:
        trigger.record_outcome(success)
    trigger.record_experiences(5)
    assert not trigger.should_adapt()  # 9 outcomes: not a full window
    trigger.record_outcome(True)
    assert trigger.success_rate == 0.9 and not trigger.should_adapt()
    trigger.record_outcome(False)
    trigger.record_outcome(False)  # last 10: 7 successes = 0.7 < 0.8
    assert trigger.should_adapt()
    trigger.job_queued("job-1")
    assert not trigger.should_adapt() and trigger.state().pending_job_id == "job-1"
    for _ in range(10):
        trigger.record_outcome(False)
    assert not trigger.should_adapt()  # one job at a time
    trigger.job_finished("job-1")
    assert not trigger.should_adapt()  # ... and only with data not adapted on yet
    trigger.record_experiences(1)
    assert trigger.should_adapt()


def test_trigger_window_restarts_when_the_serving_adapter_changes(tmp_path):
    """Outcomes of the previous adapter no longer count: the window empties (on disk too) and must fill
    again with the new adapter's outcomes; the experiences not yet adapted on are kept."""
    path = tmp_path / "trigger.json"
    trigger = AdaptationTrigger(window=3, threshold=0.8, path=path)
    for _ in range(3):
        trigger.record_outcome(False, experiences=2)
    assert trigger.should_adapt()
    trigger.adapter_changed()
    state = trigger.state()
    assert state.outcomes_in_window == 0 and state.success_rate is None and not state.fires
    assert state.new_experiences == 6 and not trigger.should_adapt()
    assert AdaptationTrigger(window=3, threshold=0.8, path=path).state() == state
    trigger.record_outcome(False)
    trigger.record_outcome(False)
    assert not trigger.should_adapt()  # two outcomes of the new adapter: not a full window
    trigger.record_outcome(False)
    assert trigger.should_adapt()


def test_trigger_state_survives_a_restart(tmp_path):
    path = tmp_path / "inference" / "trigger.json"
    trigger = AdaptationTrigger(window=4, threshold=0.8, path=path)
    for success in (True, False, False):
        trigger.record_outcome(success)
    trigger.record_experiences(7)
    restarted = AdaptationTrigger(window=4, threshold=0.8, path=path)
    assert restarted.state() == trigger.state()
    restarted.record_outcome(False)
    assert restarted.should_adapt()  # the window filled across the restart
    restarted.job_queued("job-9")
    again = AdaptationTrigger(window=4, threshold=0.8, path=path)
    assert again.pending_job_id == "job-9" and not again.should_adapt()  # never a second job at once
    smaller = AdaptationTrigger(window=2, threshold=0.8, path=path)
    assert smaller.state().outcomes_in_window == 0 and smaller.last_job_id == "job-9"


def test_trigger_ignores_a_corrupt_state_file(tmp_path):
    path = tmp_path / "trigger.json"
    path.write_text("{half a json")
    trigger = AdaptationTrigger(window=3, path=path)
    assert trigger.state().outcomes_in_window == 0
    trigger.record_outcome(True)
    assert AdaptationTrigger(window=3, path=path).state().outcomes_in_window == 1


MESSAGE = r"^window must be >= 1 and threshold in \[0, 1\]$"


@pytest.mark.parametrize(
    ("window", "threshold", "valid"),
    [
        (1, 0.5, True),  # the smallest window
        (0, 0.5, False),
        (0, 1.5, False),
        (1, 0.0, True),  # both ends of [0, 1] are valid
        (1, 1.0, True),
        (1, -0.01, False),
        (1, 1.01, False),
        (1, 1.5, False),
        (3, 2.0, False),
    ],
)
def test_window_and_threshold_are_validated_at_their_bounds(
    window: int, threshold: float, valid: bool
) -> None:
    if valid:
        trigger = AdaptationTrigger(window=window, threshold=threshold)
        assert (trigger.window, trigger.threshold) == (window, threshold)
    else:
        with pytest.raises(ValueError, match=MESSAGE):
            AdaptationTrigger(window=window, threshold=threshold)


def test_defaults_are_the_papers_and_the_state_starts_empty() -> None:
    trigger = AdaptationTrigger()
    assert (trigger.window, trigger.threshold, trigger.enabled, trigger.path) == (10, 0.8, True, None)
    state = trigger.state()
    assert state.model_dump() == {
        "enabled": True,
        "window": 10,
        "threshold": 0.8,
        "outcomes_in_window": 0,
        "success_rate": None,
        "new_experiences": 0,
        "pending_job_id": None,
        "last_job_id": None,
        "fires": False,
    }
    assert trigger.pending_job_id is None and trigger.last_job_id is None


def test_state_reports_every_field_and_the_window_rolls() -> None:
    trigger = AdaptationTrigger(window=3, threshold=0.5, enabled=False)
    trigger.record_experiences(2)
    trigger.record_experiences(3)  # experiences add up
    trigger.record_outcome(True)
    assert trigger.state().success_rate == 1.0
    trigger.record_outcome(False)
    trigger.record_outcome(False)
    state = trigger.state()
    assert state.outcomes_in_window == 3
    assert state.success_rate == pytest.approx(1 / 3)
    assert state.new_experiences == 5
    assert state.enabled is False and state.window == 3 and state.threshold == 0.5
    assert state.fires is True  # the rule holds; disabled, the trigger leaves it to the caller
    assert not trigger.should_adapt()
    trigger.record_outcome(True)  # the oldest (True) outcome leaves the window of 3
    state = trigger.state()
    assert state.outcomes_in_window == 3 and state.success_rate == pytest.approx(1 / 3)
    trigger.job_queued("job-1")
    trigger.job_finished("job-1")
    state = trigger.state()
    assert state.last_job_id == "job-1" and state.pending_job_id is None and state.fires is False


def test_the_state_file_holds_exactly_the_window_the_count_and_the_jobs(tmp_path) -> None:
    path = tmp_path / "trigger.json"
    trigger = AdaptationTrigger(window=3, threshold=0.8, path=path)
    assert trigger.path == path
    trigger.record_outcome(True, experiences=2)
    trigger.record_outcome(False)
    assert json.loads(path.read_text()) == {
        "outcomes": [True, False],
        "new_experiences": 2,
        "pending_job_id": None,
        "last_job_id": None,
    }
    trigger.job_queued("job-1")
    trigger.record_outcome(True)
    trigger.record_experiences(4)
    assert json.loads(path.read_text()) == {
        "outcomes": [True],
        "new_experiences": 4,
        "pending_job_id": "job-1",
        "last_job_id": "job-1",
    }


def test_a_restart_restores_every_field_of_the_state_file(tmp_path) -> None:
    path = tmp_path / "trigger.json"
    path.write_text(
        json.dumps(
            {
                "outcomes": [True, False, True, True],
                "new_experiences": 7,
                "pending_job_id": "job-a",
                "last_job_id": "job-b",
            }
        )
    )
    trigger = AdaptationTrigger(window=3, threshold=0.8, path=path)
    assert (trigger.pending_job_id, trigger.last_job_id) == ("job-a", "job-b")
    state = trigger.state()
    assert state.outcomes_in_window == 3  # the newest three of four
    assert state.success_rate == pytest.approx(2 / 3)
    assert state.new_experiences == 7
    assert (state.pending_job_id, state.last_job_id) == ("job-a", "job-b")


def test_a_state_file_without_fields_restores_the_defaults(tmp_path) -> None:
    path = tmp_path / "trigger.json"
    path.write_text("{}")
    trigger = AdaptationTrigger(window=2, threshold=0.8, path=path)
    state = trigger.state()
    assert state.outcomes_in_window == 0 and state.new_experiences == 0
    assert state.pending_job_id is None and state.last_job_id is None
    trigger.record_outcome(False)
    trigger.record_outcome(False)
    assert not trigger.should_adapt()  # no experiences: nothing new to adapt on
