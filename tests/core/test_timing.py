"""The per-step input rule shared by the torch rollout and the runtime's step loop."""

import pytest

from ogm_infer.timing import StepInput, step_input


def test_observed_then_fed_back_or_blank():
    assert [step_input(k, 10, "prediction") for k in (1, 10, 11, 19)] == [
        StepInput.OBSERVED, StepInput.OBSERVED, StepInput.FED_BACK, StepInput.FED_BACK]
    assert step_input(10, 10, "blank") is StepInput.OBSERVED
    assert step_input(11, 10, "blank") is StepInput.BLANK
    with pytest.raises(ValueError, match="from 1"):
        step_input(0, 10, "prediction")
    with pytest.raises(ValueError, match="feedback"):
        step_input(3, 10, "echo")
