"""Plug-in registries: built-in implementations, entry points, and run-time registrations.

A registry maps a name (``env.kind``, ``learner.kind``) to ``"module:Class"``. The module is
imported only when the name is used, so a rooms worker never imports MuJoCo. A third-party package
adds an implementation with an entry point in the registry's group, e.g. in its pyproject.toml::

    [project.entry-points."avi_orch.families"]
    grid = "my_package.grid:GridFamily"
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from typing import Generic, TypeVar

T = TypeVar("T")


class Registry(Generic[T]):
    def __init__(self, group: str, builtin: dict[str, str]) -> None:
        self.group, self.builtin = group, dict(builtin)
        self._registered: dict[str, str] = {}
        self._instances: dict[str, T] = {}
        self._entry_points: dict[str, str] | None = None  # read once: scanning installed packages is slow

    def register(self, name: str, target: str) -> None:
        """Make ``name`` use the class at ``target`` (``"module:Class"``)."""
        self._registered[name] = target
        self._instances.pop(name, None)

    def available(self) -> dict[str, str]:
        """Name -> ``module:Class``: built-ins, then entry points, then ``register`` calls."""
        if self._entry_points is None:
            self._entry_points = {ep.name: ep.value for ep in entry_points(group=self.group)}
        return self.builtin | self._entry_points | self._registered

    def get(self, name: str) -> T:
        """The implementation called ``name`` (``KeyError`` when there is none), one instance per process."""
        if name not in self._instances:
            module, _, cls = self.available()[name].partition(":")
            self._instances[name] = getattr(importlib.import_module(module), cls)()
        return self._instances[name]

    def module_of(self, name: str) -> str:
        """The module that implements ``name`` (what its jobs' code fingerprint covers)."""
        return self.available()[name].partition(":")[0]
