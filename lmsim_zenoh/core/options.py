"""Declared options: one frozen dataclass per node (and per filter) is the single source of its
command-line flags, its launch-file ``[node.options]`` table and the argv the supervisor passes.

A field is declared with :func:`opt`::

    @dataclass(frozen=True)
    class Options:
        steps: int = opt(1000, "number of commands", run="steps")
        fast: bool = opt(False, "as fast as the pipeline allows", run="fast")

Supported field types: ``bool``, ``int``, ``float``, ``str`` (each optionally ``| None``),
``tuple[tuple[float, float], ...]`` (a repeatable pair, e.g. ``--goal X Y``) and ``tuple[str, ...]``
(words: ``--keys A B`` or, positional, any number of them). A ``bool`` is a switch both ways
(``--fast`` / ``--no-fast``; a ``--no-x`` flag's other way is ``--x``). ``run`` names the run-wide value
the supervisor fills in when the launch file leaves the option unset, one of :data:`RUN_VALUES`. A
dataclass may define ``check(self)`` raising ``ValueError`` with the reason: a bad value on the command
line is then a usage error, in a launch file a config error.

Every value a declaration admits survives the round trips ``parse_argv(cls, to_argv(o)) == o`` and
``from_table(cls, to_table(o)) == o``; so that it can, :func:`specs` rejects what could not come back (an
optional option with a default other than None, a repeatable option with a default, a positional after
one that may be left out). No Zenoh here.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
import tomllib
import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import MISSING, dataclass, field
from decimal import Decimal
from types import MappingProxyType
from typing import Any

PAIRS = tuple[tuple[float, float], ...]
WORDS = tuple[str, ...]

# The run-wide values a run fills in (``opt(run=NAME)``), when the launch file leaves the option unset; the
# launch loader (lmsim_zenoh.launch.launchfile.run_values) gives exactly these. name -> where it comes from.
RUN_VALUES: Mapping[str, str] = MappingProxyType({
    "seed": "lmsim demo --seed",
    "steps": "lmsim demo --steps (headless: 1000 by default)",
    "fast": "true in a headless run",
    "scenario": "the launch file's scenario, or lmsim demo --scenario",
    "noise": "lmsim demo --noise",
    "goal": "lmsim demo --goal",
    "hide_ids": "lmsim demo --hide-ids",
    "after_goals": "lmsim demo --after-goals (headless; default stop)",
    "save": "lmsim demo --rrd",
    "journal": "the sim's journal of this run",
    "planner_journal": "a planner's journal of this run, next to the sim's (one per planner node)",
})


class UsageError(Exception):
    """A user mistake on the command line: reported as one line, exit status 2."""


class OptionError(ValueError):
    """An option has an unknown name, a wrong type or a bad value; ``str(e)`` says which."""


def opt(default: Any, help: str, *, choices: Iterable[Any] | None = None, metavar: str | None = None,
        run: str | None = None, positional: bool = False, flag: str | None = None, short: str | None = None) -> Any:
    """A declared option: its default, one line of help and how it appears on the command line
    (``--field-name`` unless ``flag`` says otherwise; ``short`` adds e.g. ``-n``); ``run``: one of
    :data:`RUN_VALUES` (TypeError otherwise: a misspelt one would silently never be filled in)."""
    _check_run(run)
    meta = {"help": help, "choices": tuple(choices) if choices is not None else None, "metavar": metavar,
            "run": run, "positional": positional, "flag": flag, "short": short}
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class Spec:
    """One option as the CLI and the launch files see it."""

    name: str
    type: type  # bool, int, float, str, tuple (pairs) or list (words)
    optional: bool  # None is a valid value (the default means "decided elsewhere")
    default: Any
    help: str
    choices: tuple[Any, ...] | None
    metavar: str | None
    run: str | None
    positional: bool
    flag: str
    short: str | None


def _check_run(run: str | None, where: str = "opt") -> None:
    if run is not None and run not in RUN_VALUES:
        raise TypeError(f"{where}: run={run!r} is not a run-wide value (run-wide values: {', '.join(RUN_VALUES)})")


def comma_list(text: str) -> list[str]:
    """The non-empty items of a comma-separated option value (``"ekf_slam, naive"`` -> two names)."""
    return [x.strip() for x in text.split(",") if x.strip()]


def specs(cls: type) -> tuple[Spec, ...]:
    """The option specs of a declared options dataclass, in field order.

    Raises TypeError for a declaration whose values could not all come back from the command line or a
    launch-file table (see the module's doc)."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        base, optional = _unwrap(hints[f.name])
        m = f.metadata
        default = f.default if f.default is not MISSING else None
        out.append(Spec(f.name, base, optional, default, m.get("help", ""), m.get("choices"), m.get("metavar"),
                        m.get("run"), bool(m.get("positional")), m.get("flag") or "--" + f.name.replace("_", "-"),
                        m.get("short")))
        _check_spec(cls, out)
    return tuple(out)


def _check_spec(cls: type, so_far: list[Spec]) -> None:
    """The last of ``so_far`` can round-trip (see the module's doc), given those before it."""
    s, where = so_far[-1], f"{cls.__name__}.{so_far[-1].name}"
    _check_run(s.run, where)
    if s.optional and s.default is not None:
        raise TypeError(f"{where}: an optional (| None) option's default must be None (None: decided elsewhere)")
    if s.type in (tuple, list) and s.default != ():
        raise TypeError(f"{where}: a repeatable option's default must be () (none given)")
    if s.type is bool and (s.positional or not s.flag.startswith("--")):
        raise TypeError(f"{where}: a bool option is a --flag (a switch both ways)")
    if s.positional and any(p.positional and (p.optional or p.type is list) for p in so_far[:-1]):
        raise TypeError(f"{where}: no positional may follow one that may be left out")


def _unwrap(tp: Any) -> tuple[type, bool]:
    args = typing.get_args(tp)
    if typing.get_origin(tp) in (types.UnionType, typing.Union):
        rest = [a for a in args if a is not type(None)]
        if len(rest) != 1:
            raise TypeError(f"unsupported option type {tp!r}")
        return _unwrap(rest[0])[0], True
    if tp in (bool, int, float, str):
        return tp, False
    if typing.get_origin(tp) is tuple:
        return (list, False) if args == (str, Ellipsis) else (tuple, False)
    raise TypeError(f"unsupported option type {tp!r}")


# --------------------------------------------------------------------------- command line

def add_to_parser(p: argparse.ArgumentParser | argparse._ArgumentGroup, cls: type) -> None:
    """Add one flag (or positional argument) per declared option."""
    for s in specs(cls):
        kw: dict[str, Any] = {"help": _help(s)}
        if s.positional:  # an optional one (``X | None``) may be left out, a word list may be empty
            extra: dict[str, Any] = {"nargs": "?", "default": None} if s.optional else {}
            if s.type is list:
                extra = {"nargs": "*", "default": list(s.default or ())}
            p.add_argument(s.name, type=str if s.type is list else s.type, metavar=s.metavar, **extra, **kw)
            continue
        kw["dest"] = s.name
        if s.type is bool:
            kw.update(action=_Switch, default=s.default, negation=negation(s.flag))
        elif s.type is tuple:
            kw.update(nargs=2, type=float, action="append", default=None,
                      metavar=tuple((s.metavar or "A B").split()))
        elif s.type is list:
            kw.update(nargs="+", action="extend", default=None, metavar=s.metavar)  # --f A B --f C: A, B, C
        else:
            kw.update(type=s.type, default=s.default, metavar=s.metavar)
            if s.choices is not None:
                kw["choices"] = s.choices
        p.add_argument(*((s.short,) if s.short else ()), s.flag, **kw)


def negation(flag: str) -> str:
    """The flag that turns a bool option off: ``--no-fast`` for ``--fast``, ``--diagonal`` for ``--no-diagonal``."""
    return "--" + flag[5:] if flag.startswith("--no-") else "--no-" + flag[2:]


class _Switch(argparse.Action):
    """A bool option both ways: its flags set True, its negation sets False (``--fast | --no-fast``)."""

    def __init__(self, option_strings: list[str], dest: str, negation: str, default: Any = None,
                 help: str | None = None) -> None:
        super().__init__([*option_strings, negation], dest, nargs=0, default=default, help=help)
        self.negation = negation

    def __call__(self, parser: Any, namespace: argparse.Namespace, values: Any, option_string: str | None = None):
        setattr(namespace, self.dest, option_string != self.negation)

    def format_usage(self) -> str:
        return " | ".join(self.option_strings)


def _help(s: Spec) -> str:
    h = s.help
    if s.default not in (None, False, (), "") and s.type is not tuple:
        h += f"; default {s.default}"
    return h.replace("%", "%%")


def from_namespace(cls: type, ns: argparse.Namespace) -> Any:
    """The options dataclass from parsed arguments (checked)."""
    values = {}
    for s in specs(cls):
        v = getattr(ns, s.name, s.default)
        if s.type is tuple:
            v = _pairs(v or ())
        elif s.type is list:
            v = tuple(v) if v is not None else s.default
        values[s.name] = v
    return _checked(cls(**values))


def from_table(cls: type, table: Mapping[str, Any], base: Any = None) -> Any:
    """The options dataclass from a launch-file table, over ``base`` (default: the declared defaults).

    Raises :class:`OptionError` for an unknown option, a wrong type or a value ``check`` rejects.
    """
    by_name = {s.name: s for s in specs(cls)}
    unknown = sorted(set(table) - set(by_name))
    if unknown:
        raise OptionError(f"unknown option(s) {', '.join(unknown)} (options: {', '.join(by_name) or 'none'})")
    values = {k: _coerce(by_name[k], v) for k, v in table.items()}
    obj = dataclasses.replace(base, **values) if base is not None else cls(**values)
    return _checked(obj)


def word_value(s: Spec | None, raw: str) -> Any:
    """A value given as one word (``--set NODE.OPTION=VALUE``), for option ``s``: a string option takes the
    word as it is; any other reads it in TOML syntax (``3``, ``0.5``, ``true``, ``[[1, 2]]``), else as a string
    (which :func:`from_table` then rejects with the option's expected type)."""
    if s is not None and s.type is str:
        return raw
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw


def _pairs(v: Any) -> tuple[tuple[float, float], ...]:
    return tuple((float(a), float(b)) for a, b in v)


# type -> (what a launch file must give, accepts(value), conversion)
_TOML_TYPES: dict[type, tuple[str, Any, Any]] = {
    bool: ("true or false", lambda v: isinstance(v, bool), bool),
    int: ("an integer", lambda v: isinstance(v, int) and not isinstance(v, bool), int),
    float: ("a number", lambda v: isinstance(v, int | float) and not isinstance(v, bool), float),
    str: ("a string", lambda v: isinstance(v, str), str),
    tuple: ("a list of [x, y] pairs", lambda v: isinstance(v, list | tuple), _pairs),
    list: ("a list of strings", lambda v: isinstance(v, list | tuple) and all(isinstance(x, str) for x in v), tuple),
}


def _coerce(s: Spec, v: Any) -> Any:
    what, accepts, convert = _TOML_TYPES[s.type]
    try:
        if not accepts(v):
            raise TypeError
        v = convert(v)
    except (TypeError, ValueError):
        raise OptionError(f"option {s.name!r}: expected {what}, got {v!r}") from None
    if s.choices is not None and v not in s.choices:
        raise OptionError(f"{what}: {v!r} is not one of {', '.join(map(str, s.choices))}")
    return v


def _checked(obj: Any) -> Any:
    check = getattr(obj, "check", None)
    if check is not None:
        try:
            check()
        except ValueError as e:
            raise OptionError(str(e)) from None
    return obj


class _RaisingParser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        raise OptionError(message)


def parse_argv(cls: type, argv: list[str], prog: str = "options") -> Any:
    """The options dataclass from command-line words (e.g. a launch file's ``args``)."""
    p = _RaisingParser(prog=prog, add_help=False)
    add_to_parser(p, cls)
    return from_namespace(cls, p.parse_args(argv))


def to_table(obj: Any) -> dict[str, Any]:
    """The launch-file table that :func:`from_table` turns back into ``obj``: options left at their default are
    omitted, but for positional ones with a value (the command line requires them, as :func:`to_argv` gives)."""
    return {s.name: v for s in specs(type(obj))
            if (v := getattr(obj, s.name)) != s.default or (s.positional and v is not None)}


_NEGATIVE = re.compile(r"^-\d+$|^-\d*\.\d+$")  # what argparse reads as a negative number, not as an option


def _dashed(w: str) -> bool:
    """Whether argparse would take the word ``w`` for an option rather than a value."""
    return w.startswith("-") and not _NEGATIVE.match(w)


def _word(v: Any) -> str:
    """One value as the command-line word that reads back as it."""
    if not isinstance(v, float):
        return str(v)
    w = repr(v)
    if _dashed(w):  # -1e-05, -inf
        w = format(Decimal(w), "f") if math.isfinite(v) else " " + w  # float() skips the space
    return w


def _flag_words(s: Spec, v: Any) -> list[str]:
    """A flag with its value(s); a value that begins with '-' is joined to its flag (``--name=-x``)."""
    if s.type is bool:
        return [s.flag if v else negation(s.flag)]
    if s.type is tuple:
        return [w for a, b in v for w in (s.flag, _word(float(a)), _word(float(b)))]
    if s.type is list:
        return [f"{s.flag}={w}" for w in v] if any(map(_dashed, v)) else [s.flag, *v]
    w = _word(v)
    return [f"{s.flag}={w}"] if _dashed(w) else [s.flag, w]


def to_argv(obj: Any) -> list[str]:
    """The command-line arguments that parse back into ``obj`` (options left at their default are omitted):
    the positional values first, in field order, then the flags; after the flags and ``--`` when a positional
    value would read as an option."""
    flags: list[str] = []
    positionals: list[str] = []
    for s in specs(type(obj)):
        v = getattr(obj, s.name)
        if s.positional:
            positionals += [] if v is None else list(v) if s.type is list else [_word(v)]
        elif v != s.default:
            flags += _flag_words(s, v)
    return [*flags, "--", *positionals] if any(map(_dashed, positionals)) else [*positionals, *flags]
