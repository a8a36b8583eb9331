"""Which control law a scenario's ``controller.type`` names, and its parameters (docs/controllers.md).

* ``cacc-dift`` (the default): Gong et al.'s CACC-DIFT, :class:`ecu.controller.Controller`,
  with its parameters as the flat keys of ``controller:`` (policy, discretisation, h_d, L, w);
* a built-in plug-in by name: ``ploeg`` (:class:`ecu.ploeg.Ploeg`);
* ``package.module:Class``: a class imported with importlib (the module must be importable:
  on ``sys.path``, or installed);
* any other name: an entry point of the group ``ecusim.controllers`` (a package's
  ``[project.entry-points."ecusim.controllers"] name = "package.module:Class"``); built-in
  names win over entry points.

A plug-in class implements :class:`ecu.plugin.LongitudinalController`; its parameters are the
scenario's ``controller.params``, validated by its ``Params`` attribute.  Every failure here
(module not found, not a class, not the Protocol, bad parameters, a constructor that refuses
the step) is a ``ValueError`` with a one-line message, which the scenario loader turns into a
:class:`ecusim.scenario.ScenarioError` naming the key.

Naming a module imports it, and importing runs its code: a scenario's ``type`` is code it
asks to run, like a pytest plugin, so run scenarios from elsewhere only if you trust them
(standard-library modules, which never hold a plug-in and of which some act on import, are
refused before any import).
"""

from __future__ import annotations

import importlib
import math
import sys
from collections.abc import Mapping
from functools import cache
from importlib.metadata import entry_points
from types import MappingProxyType
from typing import Any

from pydantic import BaseModel, ValidationError

from ecu.ploeg import Ploeg
from ecu.plugin import LongitudinalController, PluginSpec

#: the entry-point group of packaged controllers
GROUP = "ecusim.controllers"
#: the default: CACC-DIFT, which is not a plug-in (the ECU and the twin run it directly)
DEFAULT = "cacc-dift"
#: plug-ins that ship with ecu-sim
BUILTIN: dict[str, type] = {"ploeg": Ploeg}
#: a controller type: a name (built-in or entry point) or package.module:Class
TYPE_RE = r"^(?:[a-z][a-z0-9_.-]{0,63}|[A-Za-z_][A-Za-z0-9_.]{0,199}:[A-Za-z_][A-Za-z0-9_.]{0,99})$"

_PROTOCOL = ("step", "reset")


def _why(exc: BaseException) -> str:
    """The exception in one line (a ValueError's message alone: it says what was wrong)."""
    text = " ".join(str(exc).split())
    if isinstance(exc, ValueError) and text:
        return text
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _import(name: str) -> Any:
    module_name, _, qualname = name.partition(":")
    if module_name.split(".")[0] in sys.stdlib_module_names:  # never a plug-in; some act on import
        raise ValueError(f"{name}: {module_name!r} is a standard-library module, not a controller plug-in")
    try:
        obj: Any = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        raise ValueError(f"{name}: cannot import module {module_name!r} ({_why(exc)}; is it on sys.path or "
                         f"installed?)") from None
    except (Exception, SystemExit) as exc:  # its code ran and failed
        raise ValueError(f"{name}: importing module {module_name!r} failed ({_why(exc)})") from None
    for part in qualname.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise ValueError(f"{name}: module {module_name!r} has no {qualname!r}") from None
    return obj


def _entry_point(name: str) -> Any:
    found = list(entry_points(group=GROUP, name=name))
    if not found:
        builtin = ", ".join([DEFAULT, *BUILTIN])
        raise ValueError(f"unknown controller {name!r}: not a built-in ({builtin}), no entry point of group "
                         f"{GROUP} has that name, and it is not package.module:Class")
    try:
        return found[0].load()
    except (Exception, SystemExit) as exc:
        raise ValueError(f"{name}: loading entry point {found[0].value!r} of group {GROUP} failed "
                         f"({_why(exc)})") from None


@cache
def load(name: str) -> type:
    """The plug-in class ``name`` names (not for ``cacc-dift``); ValueError (one line) if none."""
    if name == DEFAULT:
        raise ValueError(f"{DEFAULT} is built into the ECU, not a plug-in class")
    obj = BUILTIN.get(name)
    if obj is None:
        obj = _import(name) if ":" in name else _entry_point(name)
    if not isinstance(obj, type):
        raise ValueError(f"{name}: is a {type(obj).__name__}, not a class")
    missing = [m for m in _PROTOCOL if not callable(getattr(obj, m, None))]
    if missing:
        raise ValueError(f"{name}: {obj.__qualname__} does not implement the LongitudinalController protocol "
                         f"(step(inputs) -> Command, reset()): no {' or '.join(missing)}()")
    return obj


def parameters(cls: type, params: Mapping[str, Any]) -> Any:
    """The plug-in's parameters: its ``Params`` (a pydantic model, or any callable taking the
    keyword arguments) applied to ``params``, or ``params`` read-only if it has none."""
    make = getattr(cls, "Params", None)
    if make is None:
        return MappingProxyType(dict(params))
    if isinstance(make, type) and issubclass(make, BaseModel):
        try:
            return make.model_validate(dict(params))
        except ValidationError as exc:
            err = exc.errors()[0]
            loc = ".".join(str(p) for p in err["loc"])
            msg = "unknown key" if err["type"] == "extra_forbidden" else err["msg"]
            raise ValueError(f"{loc}: {msg}" if loc else msg) from None
    try:
        return make(**params)
    except (TypeError, ValueError) as exc:
        raise ValueError(_why(exc)) from None


def headway(name: str, params: Mapping[str, Any], default: float) -> float:
    """The time headway of the plug-in's spacing policy (its static ``headway(params)``, a finite
    h > 0 s), else ``default``."""
    cls = load(name)
    fn = getattr(cls, "headway", None)
    if not callable(fn):
        return default
    try:
        h = float(fn(parameters(cls, params)))
    except (Exception, SystemExit) as exc:
        raise ValueError(f"{name}: headway(params) failed ({_why(exc)})") from None
    if not (math.isfinite(h) and h > 0.0):
        raise ValueError(f"{name}: headway(params) = {h} is not a time headway (a finite h > 0 s)")
    return h


def spec(name: str, params: Mapping[str, Any], T: float, offset: float) -> PluginSpec:
    """The plug-in as the ECUs build it, checked by building one for vehicle 1 (a constructor that
    refuses the parameters or the step raises here, at load time, not in an ECU process)."""
    cls = load(name)
    p = parameters(cls, params)

    def make(vehicle: int) -> LongitudinalController:
        ctrl: LongitudinalController = cls(p, vehicle, T)
        return ctrl

    try:
        make(1)
    except (Exception, SystemExit) as exc:
        raise ValueError(f"{name} cannot be built with T = {T:g} s: {_why(exc)}") from None
    return PluginSpec(name=name, make=make, T=T, offset=offset)
