"""The faults of vector-env copies, as exceptions every backend raises."""

from __future__ import annotations


class EnvWorkerError(RuntimeError):
    """An env copy raised an exception or its worker process died; the vector env is closed.

    :ivar index: the env copy (None when unknown); ``indices``: all the copies concerned.
    :ivar worker_traceback: the traceback text from the worker process (async backend), else None.
    """

    def __init__(self, message: str, index: int | None = None, indices: list[int] | None = None) -> None:
        super().__init__(message)
        self.index, self.worker_traceback = index, None
        self.indices = list(indices) if indices is not None else ([] if index is None else [index])


class EnvTimeoutError(TimeoutError):
    """Worker processes did not answer within ``step_timeout``; they were killed, the vector env is closed.

    :ivar indices: the env copies that did not answer.
    """

    def __init__(self, message: str, indices: list[int] | None = None) -> None:
        super().__init__(message)
        self.indices = list(indices or [])


class NonFiniteEnvError(FloatingPointError):
    """An env copy returned NaN or inf in an observation, the state or the reward.

    :ivar index: the first such copy; ``what`` lists where the numbers were not finite.
    """

    def __init__(self, message: str, index: int | None = None, what: list[str] | None = None) -> None:
        super().__init__(message)
        self.index, self.what = index, list(what or [])
