"""The progress bar of :meth:`Trainer.learn <marl_lookahead.algos.Trainer.learn>`.

It counts env steps as they are collected (one update per vector step, like SB3's bar), shows tqdm's
steps/s and, once an iteration has run longer than ``phase_after_s``, the phase the trainer is in
(``rollout``, ``update``, ``model fit``, ``lookahead``), so a long iteration never looks hung.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager


class TrainingProgress:
    """A tqdm bar over ``total`` env steps; with ``enabled=False`` every method does nothing.

    :param total: env steps of the ``learn`` call.
    :param phase_after_s: seconds into an iteration after which its phase is shown (and from then on,
        in every iteration).
    """

    def __init__(self, total: int, enabled: bool = True, phase_after_s: float = 3.0) -> None:
        self.bar = None
        if enabled:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=int(total), unit="steps", dynamic_ncols=True)
        self.phase_after_s = phase_after_s
        self.postfix: dict[str, str] = {}
        self.current = ""
        self.show_phase = False
        self.iteration_start = time.perf_counter()

    def advance(self, steps: int) -> None:
        """``steps`` more env steps collected (called after every vector step of a rollout)."""
        if self.bar is not None:
            self._check_phase_display()
            self.bar.update(steps)

    @contextmanager
    def phase(self, name: str) -> Iterator[None]:
        """The ``with`` block is phase ``name`` of the current iteration."""
        if self.bar is not None:
            self.current = name
            self._check_phase_display()
            if self.show_phase:
                self._show(phase=name)
        yield

    def end_iteration(self, steps: int, ep_rew_mean: float | None) -> None:
        """An iteration ended with ``steps`` env steps done in this ``learn`` call (the bar is set to it:
        dropped non-finite steps do not count) and the latest mean episode return."""
        if self.bar is None:
            return
        self._check_phase_display()
        self.bar.n = steps
        self._show(**({} if ep_rew_mean is None else {"ep_rew_mean": f"{ep_rew_mean:.3g}"}))
        self.iteration_start = time.perf_counter()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()

    def _check_phase_display(self) -> None:
        if not self.show_phase and time.perf_counter() - self.iteration_start > self.phase_after_s:
            self.show_phase = True
            self._show(phase=self.current)

    def _show(self, **values: str) -> None:
        self.postfix.update(values)
        self.bar.set_postfix(self.postfix, refresh=True)


NO_PROGRESS = TrainingProgress(0, enabled=False)  # what the trainer reports to outside ``learn``
