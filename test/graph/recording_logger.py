"""A logger for tests of the nodes' ROS-free logic: it keeps each line as (level, text)."""
from __future__ import annotations

from typing import Callable


class RecordingLogger:
    """``graph.threads.Logger`` that appends (level, text) to ``lines``; ``on_line`` runs
    after each (a test waiting for a line releases a semaphore there)."""

    def __init__(self, lines: list | None = None,
                 on_line: Callable[[], None] | None = None) -> None:
        self.lines = [] if lines is None else lines
        self._on_line = on_line

    def _add(self, level: str, text: str) -> None:
        self.lines.append((level, text))
        if self._on_line is not None:
            self._on_line()

    def info(self, text: str) -> None:
        self._add("info", text)

    def warning(self, text: str) -> None:
        self._add("warning", text)

    def error(self, text: str) -> None:
        self._add("error", text)

    def fatal(self, text: str) -> None:
        self._add("fatal", text)
