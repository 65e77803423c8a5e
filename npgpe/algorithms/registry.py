"""The learner registry: names (and aliases) to classes and their default hyper-parameters.

Each family module registers its learners once at import (``register_learner``); everything else
looks them up by name. The registry knows nothing of tasks: a task's per-learner defaults are
passed in as a mapping (``TaskSpec.learner_defaults``) by the training layer, where the two meet.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from npgpe.algorithms.base import Hparams, Learner, is_parameter_based


@dataclass(frozen=True)
class Registration:
    """A registered learner: its class and the defaults that override its ``Hparams`` fields."""

    name: str
    cls: type
    defaults: dict[str, Any]


_REGISTRY: dict[str, Registration] = {}
_ALIASES: dict[str, str] = {}


def register_learner(name: str, cls: type, defaults: dict[str, Any] | None = None,
                     aliases: tuple[str, ...] = ()) -> type:
    """Make learner class ``cls`` available as ``name`` (and ``aliases``) to ``make_learner``,
    ``npgpe.train`` and ``npgpe train --learner``. ``cls`` follows the :class:`Learner` protocol and
    has an ``Hparams`` dataclass; ``defaults`` override its field defaults for this name."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"a learner name must be a non-empty string, got {name!r}")
    taken = [n for n in (name, *aliases) if n in _REGISTRY or n in _ALIASES]
    if taken:
        raise ValueError(f"learner {taken[0]!r} is already registered")
    hparams_type = getattr(cls, "Hparams", None)
    if not (isinstance(hparams_type, type) and issubclass(hparams_type, Hparams)):
        raise ValueError(f"learner {name!r}: {getattr(cls, '__name__', cls)!r} needs an Hparams dataclass "
                         f"(a subclass of npgpe.algorithms.Hparams)")
    if not (is_parameter_based(cls) or (hasattr(cls, "act") and hasattr(cls, "learn"))):
        raise ValueError(f"learner {name!r}: {cls.__name__} must define ask/tell or act/learn")
    defaults = dict(defaults or {})
    known = {f.name for f in fields(hparams_type)}
    unknown = sorted(set(defaults) - known)
    if unknown:
        raise ValueError(f"learner {name!r}: unknown hyper-parameter(s) {', '.join(unknown)} in defaults")
    _REGISTRY[name] = Registration(name, cls, defaults)
    for alias in aliases:
        _ALIASES[alias] = name
    return cls


def learner_names(aliases: bool = True) -> tuple[str, ...]:
    """The registered learner names (with their aliases)."""
    return tuple(sorted([*_REGISTRY, *(_ALIASES if aliases else ())]))


def canonical_name(name: str) -> str:
    """The registered name behind ``name`` (an alias resolves to its learner)."""
    name = _ALIASES.get(name, name)
    if name not in _REGISTRY:
        raise ValueError(f"unknown learner {name!r}; known: {', '.join(learner_names())}")
    return name


def learner_class(name: str) -> type:
    return _REGISTRY[canonical_name(name)].cls


def identity_hparams(name: str, hparams: Mapping[str, Any]) -> dict[str, Any]:
    """``hparams`` of learner ``name`` without its neutral options (``number(neutral=True)``) that are at
    their defaults: what identifies a run, the same before and after such an option was added."""
    if not isinstance(hparams, Mapping):  # malformed: left to the config's own check
        return hparams
    try:
        declared = fields(learner_class(name).Hparams)
    except (KeyError, ValueError):  # an unknown learner: nothing to drop, its own check names it
        return dict(hparams)
    defaults = {f.name: f.default for f in declared}
    neutral = {f.name: f.metadata["neutral"] for f in declared if f.metadata.get("neutral")}

    def at_default(key):
        return hparams.get(key, defaults[key]) == defaults[key]

    return {k: v for k, v in hparams.items()
            if not (k in neutral and at_default(k) and (neutral[k] is True or at_default(neutral[k])))}


def ran_with(name: str, stored: Mapping[str, Any]) -> dict[str, Any]:
    """The hyper-parameters a stored run of learner ``name`` ran with: ``stored`` (its resolved set), and an
    option added since, absent there, at the learner's own default, which is what it ran with (not at a
    task default that came later)."""
    return {**learner_class(name).Hparams().to_dict(), **stored}


def default_hparams(name: str, task_defaults: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, Any]:
    """The hyper-parameters of learner ``name``: its class defaults, its registration's, then
    ``task_defaults[name]`` (a task's per-learner defaults, ``TaskSpec.learner_defaults``; None: none)."""
    registration = _REGISTRY[canonical_name(name)]
    hparams = registration.cls.Hparams().to_dict()
    hparams.update(registration.defaults)
    hparams.update((task_defaults or {}).get(registration.name, {}))
    return hparams


def resolve_hparams(name: str, task_defaults: Mapping[str, Mapping[str, Any]] | None = None,
                    **overrides) -> Hparams:
    """The typed, checked hyper-parameters of ``name`` with ``task_defaults`` and ``overrides``;
    ValueError (one line, naming the learner and the key) for an unknown key or a bad value."""
    name = canonical_name(name)
    values = default_hparams(name, task_defaults)
    unknown = sorted(set(overrides) - set(values))
    if unknown:
        raise ValueError(f"{name}: unknown hyper-parameter(s) {', '.join(unknown)}; known: {', '.join(sorted(values))}")
    values.update(overrides)
    try:
        return _REGISTRY[name].cls.Hparams(**values)
    except ValueError as error:
        raise ValueError(f"{name}: {error}") from None


def make_learner(name: str, controller, rngs, task_defaults: Mapping[str, Mapping[str, Any]] | None = None,
                 **hparams) -> Learner:
    """The learner ``name`` for ``controller`` with K = len(rngs) trials; ``task_defaults``: a task's
    per-learner defaults (``TaskSpec.learner_defaults``)."""
    return learner_class(name)(controller, rngs, resolve_hparams(name, task_defaults, **hparams))
