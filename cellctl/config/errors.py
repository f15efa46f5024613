"""Configuration errors that tell the operator where, what, and what is allowed."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ConfigProblem:
    source: str  # "config/cell.yaml:12" or "--set profiler.method"
    key: str  # dotted key, e.g. "profiler.fill.under_max"
    value: object
    message: str  # what is wrong and what is allowed

    def __str__(self) -> str:
        shown = "(missing)" if self.value is _MISSING else repr(self.value)
        return f"{self.source}: {self.key} = {shown}: {self.message}"


class _Missing:
    def __repr__(self) -> str:
        return "(missing)"


_MISSING = _Missing()


class ConfigError(Exception):
    """Raised at start-up for any bad configuration; carries every problem found, not just the first."""

    def __init__(self, problems: list[ConfigProblem] | str):
        if isinstance(problems, str):
            self.problems: list[ConfigProblem] = []
            text = problems
        else:
            self.problems = problems
            text = "invalid configuration:\n" + "\n".join(f"  {p}" for p in problems)
        super().__init__(text)
