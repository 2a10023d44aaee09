"""The method registry: every method of the study, found by its name.

A method registers itself where it is defined, with :func:`register` as a class (or factory)
decorator: its name, its label in tables and figures, the settings it reads from params.yaml
``methods.<name>`` (each a :class:`Setting`, declared once, here or on the learner), and whether
it keeps a memory. Whether it needs task boundaries is the learner's own ``task_based``
attribute. :func:`methods` loads the built-in learners of this package and every method that a
package outside this repository declares in the entry point group :data:`ENTRY_POINT_GROUP`::

    # pyproject.toml of your package
    [project.entry-points."h2c.methods"]
    my_method = "my_package.my_method"      # a module whose import calls register(...)

Loading happens on the first call of :func:`methods`, never at import of this module.
"""
from __future__ import annotations

import difflib
import functools
import importlib
import importlib.metadata
import pkgutil
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import torch
from pydantic import create_model
from torch import nn

from pipeline.params import Number, Section, parse_value

from h2c.interface import Learner, LossFn

#: Entry point group through which other packages add methods.
ENTRY_POINT_GROUP = "h2c.methods"


@dataclass(frozen=True)
class Setting:
    """One setting of a method (params.yaml ``methods.<name>.<setting>``): an int or a float in a range."""

    name: str
    kind: type[int] | type[float]
    low: float
    low_open: bool = False  # True: the value must exceed ``low``
    high: float | None = None
    help: str = ""

    @property
    def annotation(self) -> Any:
        """The setting's type for its method's params model (:class:`pipeline.params.Section`)."""
        return Number(integer=self.kind is int, low=self.low, low_open=self.low_open, high=self.high)


# Settings several methods share (each method lists those it reads).
ALPHA = Setting("alpha", float, 0.0, help="weight of the replay / distillation term")
BETA = Setting("beta", float, 0.0, help="DER++: replayed task loss; H2C: completion-buffer replay")
REPLAY_BATCH = Setting("replay_batch", int, 1, help="memory samples replayed per step (A-GEM: the reference sample)")
COMPARE = Setting("compare", int, 1, help="B: memory samples each new sample's gradient is compared with")


@dataclass(frozen=True)
class Method:
    """A registered method: how to build its learner and what it reads."""

    name: str
    label: str
    factory: Callable[..., Learner]
    settings: tuple[Setting, ...] = ()
    memory: bool = True  # False: no buffer (one run per seed, run directory bs0)
    joint: bool = False  # trained on the union of the tasks seen so far (the Joint upper bound)
    source: str = field(default="", compare=False)  # module that registered it

    @property
    def setting_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.settings)

    @functools.cached_property
    def settings_model(self) -> type[Section]:
        """The typed model of params ``methods.<name>``: exactly the declared settings, each required."""
        fields: dict[str, Any] = {s.name: (s.annotation, ...) for s in self.settings}
        return create_model(f"methods.{self.name}", __base__=Section, **fields)

    def parse_settings(self, entry: Any, source: str = "params.yaml") -> dict[str, float | int]:
        """params ``methods.<name>`` checked (:attr:`settings_model`); a method without settings may omit it."""
        if entry is None and not self.settings:
            entry = {}
        return parse_value(self.settings_model, entry, f"methods.{self.name}", source).model_dump()

    @property
    def task_based(self) -> bool:
        return bool(getattr(self.factory, "task_based", False))

    def build(self, model: nn.Module, loss_fn: LossFn, *, lr: float, generator: torch.Generator, buffer_size: int,
              settings: dict[str, Any]) -> Learner:
        """The learner around ``model``; ``settings`` must hold exactly :attr:`setting_names`, each in range
        (:meth:`parse_settings`)."""
        kwargs: dict[str, Any] = {"lr": lr, "generator": generator,
                                  **self.parse_settings(settings, source=f"method {self.name!r}")}
        if self.memory:
            if buffer_size <= 0:
                raise ValueError(f"method {self.name!r} replays a memory: it needs a positive buffer_size, got {buffer_size}")
            kwargs["buffer_size"] = buffer_size
        learner = self.factory(model, loss_fn, **kwargs)
        if not isinstance(learner, Learner):
            raise TypeError(f"method {self.name!r} ({self.source}) built a {type(learner).__name__}, not an h2c.interface.Learner")
        return learner


_REGISTRY: dict[str, Method] = {}
_LOADED = False
F = TypeVar("F", bound=Callable[..., Learner])


def register(name: str, *, label: str, settings: tuple[Setting, ...] = (), memory: bool = True,
             joint: bool = False) -> Callable[[F], F]:
    """Class (or factory) decorator: register the method ``name``; returns the class unchanged.

    The factory is called as ``factory(model, loss_fn, *, lr, generator, [buffer_size,] **settings)``
    (``buffer_size`` only when ``memory``).
    """
    if not name.isidentifier() or name != name.lower():
        raise ValueError(f"method name {name!r}: expected a lower-case identifier (it names run directories and stages)")

    source = sys._getframe(1).f_globals.get("__name__", "?")  # the module that registers (not the factory's)

    def decorate(factory: F) -> F:
        if name in _REGISTRY and _REGISTRY[name].source != source:
            raise ValueError(f"method {name!r} is registered twice: by {_REGISTRY[name].source} and by {source}")
        _REGISTRY[name] = Method(name, label, factory, tuple(settings), memory, joint, source)
        return factory

    return decorate


def methods() -> dict[str, Method]:
    """Every registered method by name: this package's learners (by module name), then the others' (loaded once)."""
    global _LOADED
    if not _LOADED:
        _LOADED = True
        package = importlib.import_module(__package__)
        for info in sorted(pkgutil.iter_modules(package.__path__), key=lambda i: i.name):
            if not info.name.startswith("_") and info.name != "registry":
                importlib.import_module(f"{__package__}.{info.name}")
        for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
            try:
                ep.load()
            except Exception as exc:  # a broken plug-in is named, not a traceback from importlib
                raise ImportError(f"entry point {ep.name} = {ep.value!r} (group {ENTRY_POINT_GROUP}) failed to load: "
                                  f"{type(exc).__name__}: {exc}") from exc
    order = {name: i for i, name in enumerate(_REGISTRY)}  # registration order within a module
    builtin = f"{__package__}."
    ranked = sorted(_REGISTRY.values(), key=lambda m: (not m.source.startswith(builtin), m.source, order[m.name]))
    return {m.name: m for m in ranked}


def get_method(name: str) -> Method:
    """The method ``name``; an unknown name is a ValueError listing the known ones (with a did-you-mean)."""
    known = methods()
    if name not in known:
        hint = difflib.get_close_matches(str(name), list(known), n=1, cutoff=0.6)
        raise ValueError(f"unknown method {name!r}" + (f" (did you mean {hint[0]!r}?)" if hint else "")
                         + f"; known methods: {', '.join(known)}")
    return known[name]
