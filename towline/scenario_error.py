"""The one error of bad scenario input (``towline.scenario``): which file, which key, what is wrong."""

from __future__ import annotations


class ScenarioError(ValueError):
    """A bad scenario file, key or value. ``str()`` is the one-line message for users."""

    def __init__(self, source: str, key: str, problem: str):
        self.source, self.key, self.problem = source, key, problem
        super().__init__(f"{source}: {key}: {problem}")
