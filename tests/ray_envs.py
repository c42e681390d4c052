"""Envs with injected faults for the Ray tests (importable by Ray workers: conftest puts tests/ on their
PYTHONPATH and runs :func:`register` in each of them)."""

import os
import time

from marl_lookahead.envs.toy import MaskedLanes, TwoVariable

FAULTS = ("raise", "exit", "hang")


class Faulty:
    """Mixin: a copy faults at its ``at_step``-th step, once per ``marker`` file (the first copy to get
    there creates it; no marker: never): ``"raise"`` an exception, ``"exit"`` its process, ``"hang"``."""

    def __init__(self, marker: str | None = None, fault: str = "raise", at_step: int = 1, **kwargs) -> None:
        assert fault in FAULTS
        super().__init__(**kwargs)
        self.marker, self.fault, self.at_step, self.steps = marker, fault, at_step, 0

    def step(self, actions):
        self.steps += 1
        if self.marker is not None and self.steps == self.at_step and self._first():
            if self.fault == "raise":
                raise RuntimeError("injected fault")
            if self.fault == "exit":
                os._exit(1)
            time.sleep(3600)
        return super().step(actions)

    def _first(self) -> bool:
        try:  # created exclusively: of copies that get here at once, only one faults
            os.close(os.open(self.marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
            return True
        except FileExistsError:
            return False


class FaultyTwoVariable(Faulty, TwoVariable):
    pass


class FaultyLanes(Faulty, MaskedLanes):
    pass


def register() -> None:
    import marl_lookahead as ml

    ml.register("test/FaultyTwoVariable-v0", "ray_envs:FaultyTwoVariable", override=True)
    ml.register("test/FaultyLanes-v0", "ray_envs:FaultyLanes", override=True)
