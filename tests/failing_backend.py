"""A loaded backend whose ``run`` fails on purpose at a chosen call, for tests that a push which
fails after validation leaves the stream as it was."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

from ogm_infer import ExportedModel


class InjectedFailure(RuntimeError):
    """The failure :class:`FailingBackend` raises: a backend error, not the caller's fault."""


class FailingBackend:
    """Delegates to ``inner``; once armed, the ``fail_at``-th ``run`` on the arming thread raises
    :class:`InjectedFailure` (a re-anchor worker's calls are neither counted nor failed)."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.fail_at: int | None = None
        self.calls = 0
        self.thread: int | None = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def arm(self, fail_at: int | None) -> None:
        self.fail_at, self.calls, self.thread = fail_at, 0, threading.get_ident()

    def run(self, graph: str, feeds: dict) -> dict:
        if self.fail_at is not None and threading.get_ident() == self.thread:
            self.calls += 1
            if self.calls == self.fail_at:
                raise InjectedFailure(f"injected failure at backend call {self.calls}")
        return self.inner.run(graph, feeds)

    def fail_each_call(self, push: Callable[[], Any], after_failure: Callable[[], None]
                       ) -> tuple[int, Any]:
        """Run ``push`` with its first call failing, then its second, and so on, calling
        ``after_failure`` after each; the first run that makes fewer calls than the one armed
        to fail succeeds. Returns the failures and that run's result."""
        k = 1
        while True:
            self.arm(k)
            try:
                result = push()
            except InjectedFailure:
                after_failure()
                k += 1
                continue
            finally:
                self.arm(None)
            return k - 1, result


def failing_model(export_dir) -> tuple[ExportedModel, FailingBackend]:
    """The export loaded behind a :class:`FailingBackend` (not armed)."""
    model = ExportedModel.load(export_dir, backend="onnxruntime")
    backend = FailingBackend(model.backend)
    return ExportedModel(model.export_dir, model.metadata, model.manifest, backend), backend
