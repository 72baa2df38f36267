"""The contract between the per-actuator pipeline and the models and rules it runs.

Each window of samples (:class:`piezowatch.models.window.Window`) passes through an
ordered list of stages. A stage reads the window and the *products* of the stages before
it, and makes one product of its own: a frozen dataclass it declares (a :class:`Product`),
whose scalar fields are record keys (floats or None, units in the names: ``ipp_a``,
``temp_rise_c``) and whose other fields, marked :func:`internal`, are arrays or spans a
later stage of the same window may use (never state: they die with the window).

A stage declares what it needs and what it makes::

    requires = (CurrentFit, PhysicalState)   # products of earlier stages
    provides = FaultSignals                  # its own

and :func:`check_order` refuses a pipeline where a stage needs a product no stage before
it makes: the data flow is declared, checked when the pipeline is built, and cannot form
a cycle. Nothing reaches a stage from an earlier window except its own state, which it
keeps JSON-serialisable (:meth:`Stage.to_dict`, :meth:`Stage.load`) so the monitor
checkpoints and resumes it. Impacts and other events go to ``ctx.events``, alert
transitions to ``ctx.alerts``, driver commands to ``ctx.commands``.

The window's record is every product's record keys together: one point of the actuator's
series (report.json, the state topic); the rule engine reads it.

>>> from dataclasses import dataclass
>>> @dataclass(frozen=True)
... class Peak(Product):
...     ipp_a: float | None
...     samples: object = internal(None)
>>> Peak.record_keys(), Peak(0.2, samples=[1, 2]).record()
(('ipp_a',), {'ipp_a': 0.2})
>>> class Needs:
...     name, requires, provides = "needs", (Peak,), None
>>> try:
...     check_order([Needs()])
... except PipelineError as err:
...     print(err)
stage 'needs' requires Peak, which no stage before it provides
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol, TypeVar

from piezowatch.models.descriptor import Descriptor
from piezowatch.rules.alert import AlertEvent

P = TypeVar("P", bound="Product")


def internal(default: Any = None) -> Any:
    """A product field that is no record key (an array, a span list) for later stages."""
    return field(default=default, compare=False, repr=False, metadata={"record": False})


class Product:
    """Base of what a stage hands on: a frozen dataclass; its scalar fields are record keys."""

    _keys: ClassVar[tuple[str, ...] | None] = None

    @classmethod
    def record_keys(cls) -> tuple[str, ...]:
        keys = cls.__dict__.get("_keys")
        if keys is None:
            keys = tuple(f.name for f in dataclasses.fields(cls) if f.metadata.get("record", True))
            cls._keys = keys
        return keys

    def record(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.record_keys()}


class Products:
    """The products of one window so far, by type, and the record they add up to."""

    def __init__(self, record: dict[str, Any]):
        self.record = record
        self._by_type: dict[type, Product] = {}

    def __getitem__(self, kind: type[P]) -> P:
        return self._by_type[kind]  # type: ignore[return-value]

    def add(self, product: Product) -> None:
        self._by_type[type(product)] = product
        self.record.update(product.record())


@dataclass
class ActuatorContext:
    """What a stage may know about the actuator besides the window."""

    site: str
    actuator: str
    descriptor: Descriptor
    events: list[dict[str, Any]] = field(default_factory=list)   # impacts etc., drained by the pipeline
    alerts: list[AlertEvent] = field(default_factory=list)       # transitions, drained by the pipeline
    commands: list[dict[str, Any]] = field(default_factory=list)  # cmd messages for the driver (docs/contract.md)
    config: dict[str, Any] = field(default_factory=dict)         # the [models]/[rules]/[compensation] sections
    calibration: dict[str, dict[str, Any]] = field(default_factory=dict)  # model -> params (--params), this actuator's
    _rule_env: tuple[Any, dict[str, Any]] | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def actuator_id(self) -> str:
        return f"{self.site}/{self.actuator}"

    def section(self, name: str) -> dict[str, Any]:
        """The ``[models.<name>]`` configuration section ({} when absent)."""
        return dict((self.config or {}).get("models", {}).get(name) or {})

    def params(self, model: str) -> dict[str, Any] | None:
        """This actuator's calibrated parameters of ``model`` (``--params``), None when not
        calibrated (the stage then writes None in its keys)."""
        return self.calibration.get(model)

    def rule_env(self) -> dict[str, Any]:
        """What rule expressions read besides the record: the descriptor's fields, ``site`` and
        ``actuator`` (read only). Built once per descriptor, which is frozen and replaced (not
        changed) on a meta message, and shared by every stage that evaluates rules."""
        cached = self._rule_env
        if cached is None or cached[0] is not self.descriptor:
            env = {**self.descriptor.to_dict(), "site": self.site, "actuator": self.actuator}
            cached = self._rule_env = (self.descriptor, env)
        return cached[1]


class Stage(Protocol):
    name: str
    requires: tuple[type[Product], ...]
    provides: type[Product] | None

    def process(self, window: Any, inputs: Products, ctx: ActuatorContext) -> Product | None:
        """This window's product (of type ``provides``); events/alerts/commands to ``ctx``."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable state."""

    def load(self, state: dict[str, Any]) -> None:
        """Restore the state written by :meth:`to_dict`."""


class PipelineError(ValueError):
    """A pipeline whose stages do not fit together (named in the message)."""


def check_order(stages: list[Any]) -> None:
    """Every stage's ``requires`` made by a stage before it, every product made once."""
    made: dict[type, str] = {}
    for stage in stages:
        for kind in stage.requires:
            if kind not in made:
                raise PipelineError(f"stage {stage.name!r} requires {kind.__name__}, which no stage before it provides")
        kind = stage.provides
        if kind is not None:
            if kind in made:
                raise PipelineError(f"stages {made[kind]!r} and {stage.name!r} both provide {kind.__name__}")
            made[kind] = stage.name


def record_keys(stages: list[Any]) -> tuple[str, ...]:
    """The record keys the stages' products write, in stage order."""
    return tuple(k for s in stages if s.provides is not None for k in s.provides.record_keys())
