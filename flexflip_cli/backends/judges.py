"""Success judges that ask a person or read a switch: `operator` and `digital_input`."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any, TextIO

from flexflip_cli.backends.base import Judgement, TrialContext
from flexflip_cli.backends.hw_config import DigitalInputConfig
from flexflip_cli.errors import HardwareError, InputError

FAILURE_MODES = ("no_contact", "stuck_on_table", "tip_not_pocketed", "lost_contact")
_ANSWERS = {
    "s": "success", "success": "success",
    "f": "failure", "failure": "failure",
    "x": "fault", "fault": "fault",
    "k": "skip", "skip": "skip",
}


class OperatorJudge:
    """Asks the operator at a terminal: success / failure [mode] / fault / skip."""

    def __init__(self, input_fn: Callable[[str], str], output: TextIO,
                 is_tty: Callable[[], bool]) -> None:
        self._input = input_fn
        self._output = output
        self._is_tty = is_tty

    @classmethod
    def from_terminal(cls) -> OperatorJudge:
        """The process's own terminal: `input`, stdout, and whether stdin is a tty."""
        return cls(input, sys.stdout, lambda: sys.stdin.isatty())

    @staticmethod
    def check_terminal(is_tty: Callable[[], bool]) -> None:
        """InputError unless there is a terminal to ask at (checked before a sweep starts)."""
        if not is_tty():
            raise InputError("the operator judge needs a terminal (stdin is not a tty); "
                             "run the sweep at one, or choose another judge")

    def judge(self, ctx: TrialContext) -> Judgement:
        self.check_terminal(self._is_tty)
        prompt = (
            f"trial {ctx.trial_index} (x {ctx.x_mm:g} mm, z {ctx.z_mm:g} mm, "
            f"θ {ctx.theta_deg:g}°): success [s] / failure [f {'|'.join(FAILURE_MODES)}] / "
            "fault [x] / skip [k]? "
        )
        while True:
            try:
                raw = self._input(prompt)
            except EOFError:
                raise InputError("operator judge: end of input before an answer") from None
            words = raw.strip().lower().split()
            answer = _ANSWERS.get(words[0]) if words else None
            mode = words[1] if len(words) > 1 else None
            if answer is None or len(words) > 2 or (mode is not None and (
                    answer != "failure" or mode not in FAILURE_MODES)):
                self._output.write(f"not understood: {raw.strip()!r}\n")
                continue
            break
        evidence: dict[str, Any] = {"judge": "operator", "answer": raw.strip()}
        if answer == "fault":
            # The trial says nothing about the configuration: a recoverable device-level fault.
            raise HardwareError("operator: fault")
        if answer == "skip":
            return Judgement("excluded", evidence=evidence)
        return Judgement(answer, failure_mode=mode, evidence=evidence)


class DigitalInputJudge:
    """Reads one UR digital input (getDigitalInState); success when it equals `success_when`."""

    def __init__(self, receive: Any, bit: int, success_when: bool = True) -> None:
        if not 0 <= bit <= 17:
            raise ValueError(f"digital input bit must be 0..17, got {bit}")
        self._receive = receive
        self.bit = bit
        self.success_when = success_when

    @classmethod
    def from_config(cls, receive: Any, config: DigitalInputConfig) -> DigitalInputJudge:
        return cls(receive, config.bit, config.success_when)

    def judge(self, ctx: TrialContext) -> Judgement:
        try:
            state = bool(self._receive.getDigitalInState(self.bit))
        except RuntimeError as e:
            raise HardwareError(f"digital input {self.bit}: read failed: {e}") from e
        evidence = {"judge": "digital_input", "bit": self.bit, "state": state}
        return Judgement("success" if state == self.success_when else "failure",
                         evidence=evidence)
