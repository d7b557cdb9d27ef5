"""The operator prompt and the UR digital-input judge."""

from __future__ import annotations

import io
from collections.abc import Callable

import pytest

from flexflip_cli.backends.base import StripFix, TrialContext
from flexflip_cli.backends.hw_config import DigitalInputConfig
from flexflip_cli.backends.judges import DigitalInputJudge, OperatorJudge
from flexflip_cli.errors import HardwareError, InputError
from flexflip_cli.geometry import Pose
from tests.fakes.fake_rtde import FakeUr

CTX = TrialContext(trial_index=7, x_mm=60.0, z_mm=125.0, theta_deg=8.0, target=Pose(),
                   strip=StripFix(Pose()))


def answers(*lines: str) -> tuple[Callable[[str], str], list[str]]:
    prompts: list[str] = []
    queue = list(lines)

    def fn(prompt: str) -> str:
        prompts.append(prompt)
        if not queue:
            raise EOFError
        return queue.pop(0)

    return fn, prompts


@pytest.mark.parametrize(
    ("line", "outcome", "mode"),
    [("s", "success", None), ("SUCCESS", "success", None), ("f", "failure", None),
     ("f tip_not_pocketed", "failure", "tip_not_pocketed"), ("k", "excluded", None),
     (" skip ", "excluded", None)],
)
def test_answers_become_judgements(line: str, outcome: str, mode: str | None) -> None:
    fn, prompts = answers(line)
    j = OperatorJudge(fn, io.StringIO(), lambda: True).judge(CTX)
    assert (j.outcome, j.failure_mode) == (outcome, mode)
    assert j.evidence["judge"] == "operator"
    assert "trial 7 (x 60 mm, z 125 mm, θ 8°)" in prompts[0]


def test_fault_is_a_recoverable_hardware_error() -> None:
    fn, _ = answers("x")
    with pytest.raises(HardwareError, match="^operator: fault$") as err:
        OperatorJudge(fn, io.StringIO(), lambda: True).judge(CTX)
    assert err.value.recoverable


def test_unclear_answers_are_asked_again() -> None:
    fn, prompts = answers("maybe", "s tip_not_pocketed", "f flew_away", "", "f lost_contact")
    out = io.StringIO()
    j = OperatorJudge(fn, out, lambda: True).judge(CTX)
    assert (j.outcome, j.failure_mode) == ("failure", "lost_contact")
    assert len(prompts) == 5
    assert out.getvalue().count("not understood") == 4


def test_refuses_without_a_terminal_and_never_prompts() -> None:
    fn, prompts = answers("s")
    with pytest.raises(InputError, match="needs a terminal"):
        OperatorJudge(fn, io.StringIO(), lambda: False).judge(CTX)
    assert prompts == []


def test_end_of_input_is_an_input_error() -> None:
    fn, _ = answers()
    with pytest.raises(InputError, match="end of input"):
        OperatorJudge(fn, io.StringIO(), lambda: True).judge(CTX)


@pytest.mark.parametrize(("state", "success_when", "outcome"),
                         [(True, True, "success"), (False, True, "failure"),
                          (False, False, "success"), (True, False, "failure")])
def test_digital_input(state: bool, success_when: bool, outcome: str) -> None:
    ur = FakeUr(digital_in={3: state})
    judge = DigitalInputJudge.from_config(ur.receive(ur.host),
                                          DigitalInputConfig(bit=3, success_when=success_when))
    j = judge.judge(CTX)
    assert j.outcome == outcome
    assert j.evidence == {"judge": "digital_input", "bit": 3, "state": state}
    assert ur.calls[-1] == ("getDigitalInState", (3,))


def test_digital_input_read_failure_is_a_fault() -> None:
    class Dropped:
        def getDigitalInState(self, arg0: int) -> bool:
            raise RuntimeError("RTDE receive: not connected")

    with pytest.raises(HardwareError, match="digital input 0: read failed"):
        DigitalInputJudge(Dropped(), 0).judge(CTX)
