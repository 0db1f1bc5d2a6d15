"""One place per parameter: command-line flags generated from a parameters dataclass.

A stage declares its parameters once, as a dataclass whose fields carry their
default and their documentation::

    @dataclass
    class TrackParams:
        min_iou: float = param(0.3, help="box IoU to link masks")
        idle_s: float = param(30.0, flag="--idle", help="close a video after this many seconds without a frame")

(``param`` is ``dataclasses.field`` with the metadata below; a plain
``field(default=..., metadata={"help": ...})`` works the same.) Metadata keys:

- ``help`` (required for a flag): what the parameter means. It must not
  repeat the default: :func:`add_params` appends "(default: X)" itself.
- ``flag``: the flag's name (default: ``--`` + the field name, ``_`` -> ``-``).
- ``choices``: a sequence, or a callable returning one, evaluated when the
  parser is built (so choice lists come from the registries that define them).
- ``type``: the parser of one value (default: the type of the default for
  int, float and str; booleans become ``--x``/``--no-x`` switches).
- ``metavar``: as in argparse.

:func:`add_params` adds a dataclass's flags to a parser (``dest`` is the
field name), :func:`params_from_args` turns parsed flags back into an
instance, :func:`to_argv` turns an instance into the flags that reproduce it.

It also holds the value parsers shared by every command (:func:`positive_int`,
:func:`parse_categories`, :func:`parse_lam`) and the check that a restarted
service's flags agree with the parameters saved in its state
(:func:`state_differences`, :func:`resolve_saved_state`).
"""
from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

AUTO = "auto"

_MISSING = dataclasses.MISSING


class ConfigError(ValueError):
    """A service's flags cannot be used as given (the service logs the message and exits with code 2)."""


class StateConflict(ConfigError):
    """The flags differ from the parameters saved in the service's state, and neither side was chosen."""


# ---------------------------------------------------------------- value parsers

def _int_at_least(text: str | int, low: int) -> int:
    try:
        value = int(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {text!r}") from None
    if value < low or (isinstance(text, float) and text != value):
        raise argparse.ArgumentTypeError(f"must be >= {low}, got {text!r}")
    return value


def positive_int(text: str | int) -> int:
    """An integer >= 1 (argparse type)."""
    return _int_at_least(text, 1)


def non_negative_int(text: str | int) -> int:
    """An integer >= 0 (argparse type), for counts where 0 means "choose for me"."""
    return _int_at_least(text, 0)


def non_negative_float(text: str | float) -> float:
    """A finite number >= 0 (argparse type)."""
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"must be a number >= 0, got {text!r}") from None
    if not 0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return value


def parse_categories(text: str | int) -> int | str:
    """The number of categories K: a positive integer, or the word ``auto`` (returned as the string "auto")."""
    if isinstance(text, str) and text.strip().lower() == AUTO:
        return AUTO
    try:
        return positive_int(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"must be a positive integer or 'auto', got {text!r}") from None


def parse_lam(text: str | float) -> float | str:
    """Lambda of the graph: a positive number, or ``auto``."""
    if isinstance(text, str) and text.strip().lower() == AUTO:
        return AUTO
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"must be a positive number or 'auto', got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be a positive number or 'auto', got {text!r}")
    return value


# ---------------------------------------------------------------- declaring parameters

def param(default: Any = _MISSING, *, help: str, flag: str | None = None,
          choices: Sequence | Callable[[], Sequence] | None = None, type: Callable[[str], Any] | None = None,
          metavar: str | None = None, default_factory: Callable[[], Any] | Any = _MISSING) -> Any:
    """A dataclass field with its documentation and flag metadata (see the module doc)."""
    metadata = {"help": help}
    for key, value in (("flag", flag), ("choices", choices), ("type", type), ("metavar", metavar)):
        if value is not None:
            metadata[key] = value
    if default_factory is not _MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def _fields(cls, only: Iterable[str] | None = None, exclude: Iterable[str] = ()) -> list[dataclasses.Field]:
    fields = [f for f in dataclasses.fields(cls) if f.init]
    if only is not None:
        by_name = {f.name: f for f in fields}
        unknown = [n for n in only if n not in by_name]
        if unknown:
            raise ValueError(f"{cls.__name__} has no field(s) {unknown}")
        fields = [by_name[n] for n in only]
    excluded = set(exclude)
    return [f for f in fields if f.name not in excluded]


def field_default(f: dataclasses.Field) -> Any:
    if f.default is not _MISSING:
        return f.default
    if f.default_factory is not _MISSING:
        return f.default_factory()
    raise ValueError(f"field {f.name!r} has no default")


def flag_of(f: dataclasses.Field) -> str:
    return f.metadata.get("flag") or "--" + f.name.replace("_", "-")


def flags(cls, only: Iterable[str] | None = None, exclude: Iterable[str] = ()) -> dict[str, str]:
    """Field name -> flag name, for the fields :func:`add_params` would add."""
    return {f.name: flag_of(f) for f in _fields(cls, only, exclude)}


def choices_of(f: dataclasses.Field) -> list | None:
    choices = f.metadata.get("choices")
    if choices is None:
        return None
    return list(choices() if callable(choices) else choices)


def _shown(value: Any) -> str:
    return str(value).replace("%", "%%")


def add_params(parser: argparse.ArgumentParser | argparse._ArgumentGroup, cls, *,
               only: Iterable[str] | None = None, exclude: Iterable[str] = (),
               defaults: Mapping[str, Any] | None = None) -> list[str]:
    """Add a flag for each field of ``cls`` (or of ``only``, less ``exclude``); returns the field names.

    ``defaults`` overrides a field's default for this parser (the dataclass
    default otherwise). Every field needs a ``help`` in its metadata.
    """
    names = []
    for f in _fields(cls, only, exclude):
        text = f.metadata.get("help")
        if not text:
            raise ValueError(f"{cls.__name__}.{f.name} has no help text")
        default = defaults[f.name] if defaults and f.name in defaults else field_default(f)
        kwargs: dict[str, Any] = {"dest": f.name, "default": default,
                                  "help": f"{text.rstrip('.').replace('%', '%%')} (default: {_shown(default)})"}
        if isinstance(default, bool) and "type" not in f.metadata:
            kwargs["action"] = "store_true" if default is False else argparse.BooleanOptionalAction
        else:
            value_type = f.metadata.get("type")
            if value_type is None and type(default) in (int, float, str):
                value_type = type(default)
            if value_type is not None:
                kwargs["type"] = value_type
            choices = choices_of(f)
            if choices is not None:
                kwargs["choices"] = choices
            if "metavar" in f.metadata:
                kwargs["metavar"] = f.metadata["metavar"]
            elif choices is None:
                kwargs["metavar"] = flag_of(f).removeprefix("--").replace("-", "_").upper()
        parser.add_argument(flag_of(f), **kwargs)
        names.append(f.name)
    return names


def params_from_args(cls, args: argparse.Namespace, *, only: Iterable[str] | None = None,
                     exclude: Iterable[str] = (), base: Any = None):
    """An instance of ``cls`` from the parsed flags of its fields (``base`` or the defaults for the rest)."""
    values = {f.name: getattr(args, f.name) for f in _fields(cls, only, exclude) if hasattr(args, f.name)}
    return dataclasses.replace(base, **values) if base is not None else cls(**values)


def to_argv(params: Any, *, only: Iterable[str] | None = None, exclude: Iterable[str] = (),
            changed_only: bool = True) -> list[str]:
    """The flags that give ``params`` (by default only the fields that differ from their defaults)."""
    argv: list[str] = []
    for f in _fields(type(params), only, exclude):
        value = getattr(params, f.name)
        if changed_only and value == field_default(f):
            continue
        flag = flag_of(f)
        if isinstance(value, bool) and "type" not in f.metadata:
            argv.append(flag if value else "--no-" + flag.removeprefix("--"))
        else:
            argv += [flag, str(value)]
    return argv


# ---------------------------------------------------------------- saved state versus flags

@dataclasses.dataclass(frozen=True)
class Difference:
    """One parameter whose saved value differs from the one the flags give."""

    name: str
    flag: str
    saved: Any
    given: Any

    def __str__(self) -> str:
        return f"{self.flag}: saved {self.saved!r}, given {self.given!r}"


def state_differences(saved: Mapping[str, Any], given: Mapping[str, Any],
                      flag_names: Mapping[str, str] | None = None) -> list[Difference]:
    """The parameters of ``given`` whose value in ``saved`` differs (a parameter not saved is not compared)."""
    flag_names = flag_names or {}
    out = []
    for name, value in given.items():
        if name not in saved:
            continue
        old = saved[name]
        if old != value or isinstance(old, bool) != isinstance(value, bool):
            out.append(Difference(name, flag_names.get(name, "--" + name.replace("_", "-")), old, value))
    return out


RESUME, KEEP, RESET = "resume", "keep", "reset"


def resolve_saved_state(differences: Sequence[Difference], *, reset: bool = False, keep: bool = False,
                        what: str = "the saved state") -> str:
    """What a service does with its saved state: "reset" (discard it), "keep" or "resume" (nothing differs).

    Raises :class:`StateConflict` naming every differing parameter when
    they differ and neither ``reset`` (--reset-state) nor ``keep``
    (--keep-state) was asked for.
    """
    if reset and keep:
        raise ConfigError("--reset-state and --keep-state exclude each other")
    if reset:
        return RESET
    if not differences:
        return RESUME
    if keep:
        return KEEP
    listed = "; ".join(str(d) for d in differences)
    raise StateConflict(f"the flags differ from the parameters saved in {what}: {listed}. Start with the saved "
                        "flags, or pass --keep-state (resume with the saved parameters) or --reset-state "
                        "(discard the saved state and start fresh)")


def add_state_arguments(parser: argparse.ArgumentParser) -> None:
    """--reset-state / --keep-state: what to do when the flags differ from the saved parameters."""
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--reset-state", action="store_true",
                       help="discard the saved state and start fresh with the flags' parameters")
    group.add_argument("--keep-state", action="store_true",
                       help="resume the saved state with its saved parameters where they differ from the flags "
                            "(logged)")
