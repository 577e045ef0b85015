"""The one Robot/Backend interface of DESIGN.md, and the backend registry (entry points)."""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable, Sequence
from importlib.metadata import entry_points
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from csmc.types import RobotState, Twist2D

if TYPE_CHECKING:
    from csmc.scenario import Scenario

BACKEND_GROUP = "csmc.backends"


@runtime_checkable
class Robot(Protocol):
    """One robot as every controller, the leader, the metrics and the runner see it."""

    name: str

    def read(self) -> RobotState: ...

    def command(self, twist: Twist2D) -> None: ...

    def stop(self) -> None: ...


@runtime_checkable
class Backend(Protocol):
    """A world of robots and its clock: kinematic model, PyBullet, or real hardware."""

    robots: Sequence[Robot]

    def now(self) -> float: ...

    def step(self, dt: float) -> None: ...

    def close(self) -> None: ...


def check_step(dt: float) -> None:
    """Every backend's step(dt) refuses a control step that does not move its clock forward by a finite time."""
    if not 0 < dt < math.inf:
        raise ValueError(f"step: expected a finite dt > 0 s, got {dt}")


BackendFactory = Callable[..., Backend]
"""Called as factory(scenario, seed=..., **options) and returns a ready Backend."""


class UnknownBackendError(LookupError, ValueError):
    """Raised when no installed package registers the backend name asked for: a bad value, as the CLI reports it."""


_registered: dict[str, BackendFactory] = {}


def register_backend(name: str, factory: BackendFactory) -> None:
    """Register a backend at run time (tests, plugins not installed as a distribution)."""
    _registered[name] = factory


def available_backends() -> list[str]:
    """Names of every backend: registered at run time or through the entry-point group."""
    names = set(_registered) | {ep.name for ep in entry_points(group=BACKEND_GROUP)}
    return sorted(names)


def backend_factory(name: str) -> BackendFactory:
    """Find a backend factory by name without importing any backend up front."""
    if name in _registered:
        return _registered[name]
    for ep in entry_points(group=BACKEND_GROUP):
        if ep.name == name:
            return ep.load()
    raise UnknownBackendError(
        f"unknown backend {name!r}; expected one of {', '.join(available_backends()) or 'none'}"
        f" (backends register under the entry-point group {BACKEND_GROUP!r})"
    )


class BackendOptionError(ValueError):
    """An option the named backend does not take (say --robots for a simulator); `unknown` names them."""

    def __init__(self, message: str, unknown: list[str]) -> None:
        super().__init__(message)
        self.unknown = unknown


def _check_options(name: str, factory: BackendFactory, options: dict[str, Any]) -> None:
    try:
        params = inspect.signature(factory).parameters
    except (TypeError, ValueError):
        return
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return
    takes = [k for k, p in params.items() if p.kind is inspect.Parameter.KEYWORD_ONLY or p.default is not p.empty]
    takes = [k for k in takes if k != "seed"]
    unknown = sorted(set(options) - set(takes))
    if unknown:
        raise BackendOptionError(
            f"backend {name!r} does not take option(s) {', '.join(unknown)}; "
            f"expected only: {', '.join(takes) or 'none'} (for example, --robots is for --backend bridge)",
            unknown,
        )


def create_backend(name: str, scenario: Scenario, *, seed: int, **options: Any) -> Backend:
    """Build the named backend for a scenario; an option it does not take is a clear error."""
    factory = backend_factory(name)
    _check_options(name, factory, options)
    return factory(scenario, seed=seed, **options)
