"""The one command-line library of the project: typed dataclasses parsed by tyro (docs/design_notes.md,
"one CLI library").

Every option is a dataclass field; `--a.b=value` and `--a.b value` both work (nested sections are joined by
dots). Two spellings (`parse(style=...)`): commands (`pipeline`, `sim_eval/run.py`, scripts) write options
in kebab case with boolean switches (`--max-steps 5 --no-render`), the training config tree writes
`--section.field=value` with the field names as they are (`--log.progress=false`). The other rules are the
same for every entry point:

- config booleans take a value: `--x=true` / `--x=false` (also yes/no, on/off, 1/0, True/False);
- `X | None` fields take `None` for None;
- tuples and lists take one value per element: `--data.roots a b` (`--data.roots=a` for one);
- a field, section or value that does not parse stops with a message naming the option, exit 2 (BAD_INPUT);
  a dataclass's own `__post_init__` check failing does the same (`CliError`).
"""

from __future__ import annotations

import ast
import contextlib
import dataclasses
import functools
import inspect
import io
import math
import re
import sys
import textwrap
import tokenize
import types
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any

import tyro
from tyro.constructors import ConstructorRegistry, PrimitiveConstructorSpec, PrimitiveTypeInfo

from common.exitcodes import BAD_INPUT

TRUE, FALSE = ("true", "1", "yes", "on"), ("false", "0", "no", "off")
REGISTRY = ConstructorRegistry()


class CliError(ValueError):
    """A bad command line: unknown option, unparsable value or a failed dataclass check."""


def _parse_bool(text: str) -> bool:
    if text.lower() in TRUE:
        return True
    if text.lower() in FALSE:
        return False
    raise ValueError(f"{text!r} is not a bool (use true/false)")


@REGISTRY.primitive_rule
def _bool_rule(type_info: PrimitiveTypeInfo) -> PrimitiveConstructorSpec | None:
    if type_info.type is not bool:
        return None
    return PrimitiveConstructorSpec(
        nargs=1,
        metavar="{true,false}",
        instance_from_str=lambda args: _parse_bool(args[0]),
        is_instance=lambda x: isinstance(x, bool),
        str_from_instance=lambda b: ["true" if b else "false"],
    )


def _plain(text: str) -> str:
    """tyro's boxed error text as plain lines (for exception messages): title and message, no rules, no
    help excerpt."""
    lines = []
    for line in text.splitlines():
        line = re.sub(r"[╭╮╰╯│─━┃]+", " ", line).strip()
        if line.startswith(("Argument helptext", "For full helptext")):
            break
        if line and not re.fullmatch(r"[-=_ ]+", line):
            lines.append(re.sub(r"\s+", " ", line))
    if len(lines) > 1 and lines[1].startswith(lines[0]):
        lines = lines[1:]  # "Unrecognized options" title repeated by its message
    if len(lines) > 1 and lines[0] == "Value error" and lines[1].startswith("Error parsing "):
        lines = [lines[1].removeprefix("Error parsing "), *lines[2:]]  # "--steps: 'x' is not an integer"
        return " ".join(lines)
    return ": ".join([lines[0], " ".join(lines[1:])]) if len(lines) > 1 else "".join(lines)


def _sections(cls: Any, prefix: str = "") -> dict[str, tuple[str, list[str]]]:
    """{"a.b": (class name, [field names])} for a nested dataclass type ("" = the top level)."""
    hints = typing.get_type_hints(cls)
    here = prefix.rstrip(".")
    out: dict[str, tuple[str, list[str]]] = {here: (cls.__name__, [f.name for f in dataclasses.fields(cls)])}
    for f in dataclasses.fields(cls):
        hint = hints.get(f.name)
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            out.update(_sections(hint, f"{prefix}{f.name}."))
    return out


def _unknown(cls: Any, argv: Sequence[str], style: str = "config") -> str | None:
    """ "--optim.lr: OptimConfig has no field 'lr' (section optim; fields: ...)" for the first option that
    names no field."""
    sections = _sections(cls)
    for item in argv:
        if not item.startswith("--") or item in ("--help", "-h"):
            continue
        key = item[2:].partition("=")[0]
        if style == "command":
            key = key.replace("-", "_")
        section, _, name = key.rpartition(".")
        if key in sections:
            return f"--{key} is a section; set one of its fields ({', '.join(sections[key][1])})"
        if section in sections and name in sections[section][1]:
            continue
        if section not in sections:
            known = ", ".join(s for s in sections if s)
            return f"--{key}: {cls.__name__} has no section {section!r} (sections: {known})"
        owner, fields = sections[section]
        if style == "command":  # options as the user types them
            options = ", ".join("--" + f.replace("_", "-") for f in fields)
            return f"--{key.replace('_', '-')}: no such option (options: {options})"
        where = f"section {section}; " if section else ""
        return f"--{key}: {owner} has no field {name!r} ({where}fields: {', '.join(fields)})"
    return None


def parse[T](
    cls: type[T],
    argv: Sequence[str],
    *,
    default: T | None = None,
    prog: str | None = None,
    description: str | None = None,
    quiet: bool = False,
    style: str = "command",
) -> T:
    """Parse `argv` into `cls` (starting from `default` when given). `--help` prints and exits 0. A bad
    command line or a failed `__post_init__` check prints "error: <message naming the option>" and exits 2
    (BAD_INPUT); with `quiet` it raises CliError instead (for callers that report it themselves).

    `style="command"` (the `pipeline` verbs, sim_eval, scripts): `--kebab-case` options (underscores accepted
    too) and booleans as switches (`--no-render`). `style="config"` (the training config tree, torchtitan's
    way): `--section.field=value` with the field names as written and booleans taking true/false."""
    return _parse(cls, argv, default, prog, description, quiet, style, known_only=False)


def parse_known[T](cls: type[T], argv: Sequence[str], *, quiet: bool = False) -> tuple[T, list[str]]:
    """(`cls` parsed from the options of `argv` that name its fields, the other items in their order), command
    style; tyro's own `--help` is off (a field of `cls` may take `--help`). For a launcher whose own options
    choose what parses the rest (train/cli.py: `--config NAME` picks the recipe that the rest overrides)."""
    return _parse(cls, argv, None, None, None, quiet, "command", known_only=True)


def _parse(
    cls: Any,
    argv: Sequence[str],
    default: Any,
    prog: str | None,
    description: str | None,
    quiet: bool,
    style: str,
    known_only: bool,
) -> Any:
    if style not in ("command", "config"):
        raise ValueError(f"style={style!r}: expected 'command' or 'config'")
    markers = (tyro.conf.FlagConversionOff,) if style == "config" else (tyro.conf.FlagCreatePairsOff,)
    kwargs: dict[str, Any] = {
        "args": list(argv),
        "prog": prog,
        "description": description,
        "use_underscores": style == "config",
        "config": markers,
        "registry": REGISTRY,
    }
    if known_only:
        kwargs.update(return_unknown_args=True, add_help=False)
    if default is not None:
        kwargs["default"] = default
    err = io.StringIO()
    try:
        try:
            with contextlib.redirect_stderr(err):
                result = tyro.cli(cls, **kwargs)
                return (result[0], list(result[1])) if known_only else result
        except SystemExit as e:
            if e.code in (0, None):  # --help
                raise
            message = _plain(err.getvalue()) or f"bad command line {list(argv)}"
            if message.startswith("Unrecognized options") and dataclasses.is_dataclass(cls):
                message = _unknown(cls, argv, style) or message
            raise CliError(message) from None
        except (ValueError, TypeError, KeyError) as e:  # a dataclass's own check
            if isinstance(e, CliError):
                raise
            raise CliError(str(e)) from e
    except CliError as e:
        if quiet:
            raise
        name = prog or Path(sys.argv[0]).name
        print(f"error: {e}\n(run {name} --help for the options)", file=sys.stderr)
        raise SystemExit(BAD_INPUT) from None


def ranged(
    kind: type,
    low: float | None = None,
    high: float | None = None,
    *,
    above: bool = False,
    optional: bool = False,
) -> Any:
    """`Annotated[kind, ...]` for an int/float option that must satisfy low <= value <= high (`above`:
    value > low); a bad value stops at parse time naming the option and the range. `optional`: the field is
    `kind | None` and the text None gives None."""
    if above:
        span = f"> {low}"
    elif low is not None and high is not None:
        span = f"in [{low}, {high}]"
    else:
        span = f">= {low}" if low is not None else f"<= {high}"

    def from_text(args: list[str]) -> Any:
        text = args[0]
        if optional and text in ("None", "none"):
            return None
        try:
            value = kind(text)
        except ValueError:
            raise ValueError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{text!r} is not a finite number")
        too_low = low is not None and (value <= low if above else value < low)
        if too_low or (high is not None and value > high):
            raise ValueError(f"{value} is out of range: must be {span}")
        return value

    def check(value: Any) -> None:
        if value is None and optional:
            return
        from_text([repr(value) if isinstance(value, float) else str(value)])

    spec = PrimitiveConstructorSpec(
        nargs=1,
        metavar=f"{kind.__name__.upper()} ({span}{', or None' if optional else ''})",
        instance_from_str=from_text,
        is_instance=lambda x: (x is None and optional) or (isinstance(x, kind) and not isinstance(x, bool)),
        str_from_instance=lambda x: [str(x)],
    )
    text = f"{kind.__name__} {span}" + (" or None" if optional else "")
    return Annotated[kind | None if optional else kind, spec, _Range(check, text)]


def choice(names: Sequence[str], what: str) -> Any:
    """`Annotated[str, ...]` for an option that names one of `names` (a recipe, a source): any other value
    stops at parse time with "'x': unknown <what>; known: ..." naming the option."""
    known = tuple(names)

    def from_text(args: list[str]) -> str:
        if args[0] not in known:
            raise ValueError(f"{args[0]!r}: unknown {what}; known: {', '.join(known)}")
        return args[0]

    spec = PrimitiveConstructorSpec(
        nargs=1,
        metavar="{" + ",".join(known) + "}",
        instance_from_str=from_text,
        is_instance=lambda x: x in known,
        str_from_instance=lambda x: [x],
    )
    return Annotated[str, spec]


@dataclasses.dataclass(frozen=True)
class _Range:
    """The range check of a `ranged` field, for `check_ranges` (programmatic construction) and the docs."""

    check: Any
    text: str


def check_ranges(obj: Any) -> None:
    """Apply the `ranged` checks of a dataclass's fields to its values (call from `__post_init__`, so an
    options object built in code is checked like one parsed from the command line); ValueError names the
    option."""
    hints = typing.get_type_hints(type(obj), include_extras=True)
    for f in dataclasses.fields(obj):
        for meta in getattr(hints.get(f.name), "__metadata__", ()):
            if isinstance(meta, _Range):
                try:
                    meta.check(getattr(obj, f.name))
                except ValueError as e:
                    raise ValueError(f"--{f.name.replace('_', '-')}: {e}") from None


POSITIVE_INT = ranged(int, 1)
NON_NEGATIVE_INT = ranged(int, 0)
POSITIVE_FLOAT = ranged(float, 0.0, above=True)


def _type_text(hint: Any) -> str:
    """How the option reference writes a field's type."""
    for meta in getattr(hint, "__metadata__", ()):
        if isinstance(meta, _Range):
            return meta.text
    base = typing.get_args(hint)[0] if typing.get_origin(hint) is Annotated else hint
    origin, args = typing.get_origin(base), typing.get_args(base)
    if origin is typing.Literal:
        return " | ".join(str(a) for a in args)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        text = " | ".join(_type_text(a) for a in inner)
        return f"{text} or None" if len(inner) < len(args) else text
    if origin in (tuple, list):
        return f"{_type_text(args[0]) if args else 'str'} ..."
    return getattr(base, "__name__", str(base))


_ARG_CONFIG = type(tyro.conf.arg())  # what `tyro.conf.arg(help=...)` puts in a field's Annotated metadata


def _help_of(cls: Any, name: str, hint: Any) -> str:
    """A field's help as the parser prints it: `tyro.conf.arg(help=...)`, else the docstring under the field."""
    for meta in getattr(hint, "__metadata__", ()):
        if isinstance(meta, _ARG_CONFIG) and meta.help:
            return meta.help
    return field_docstrings(cls).get(name, "")


@functools.cache
def _field_help(cls: type) -> tuple[dict[str, str], dict[str, str]]:
    """({field: docstring}, {field: comment}) of the fields a class body declares, read from its source by the
    rules tyro prints help from: the string literal under the field; else the comment on its line; else the
    comment lines right above it, which also apply to the fields that follow it line by line ("a and b: ...";
    a `#:` comment to its field only). A class without source (made at run time) has none."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
        tree = ast.parse(source)
    except (OSError, TypeError, SyntaxError):
        return {}, {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    docs: dict[str, str] = {}
    fields: dict[int, tuple[str, int]] = {}  # first line -> (field, last line)
    for node, after in zip(body, [*body[1:], None], strict=True):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            fields[node.lineno] = (node.target.id, node.end_lineno or node.lineno)
            value = after.value if isinstance(after, ast.Expr) else None
            if isinstance(value, ast.Constant) and isinstance(value.value, str):
                docs[node.target.id] = inspect.cleandoc(value.value)
    lines = source.splitlines()
    inline = {
        tok.start[0]: tok.string
        for tok in tokenize.generate_tokens(io.StringIO(source).readline)
        if tok.type == tokenize.COMMENT and lines[tok.start[0] - 1][: tok.start[1]].strip()
    }
    comments: dict[str, str] = {}
    buffer: list[tuple[str, bool]] = []  # (text, is a `#:` comment)
    row = 1
    while row <= len(lines):
        text = lines[row - 1].strip()
        if row in fields:
            name, last = fields[row]
            if last in inline:
                comments[name] = inline[last].removeprefix("#:").removeprefix("#").strip()
                buffer = []
            elif buffer:
                comments[name] = " ".join(t for t, _ in buffer)
                if any(sphinx for _, sphinx in buffer) or last + 1 not in fields:
                    buffer = []
            row = last + 1
            continue
        if text.startswith("#"):
            buffer.append((text.removeprefix("#:").removeprefix("#").strip(), text.startswith("#:")))
        else:
            buffer = []
        row += 1
    return docs, comments


def field_docstrings(cls: type) -> dict[str, str]:
    """{field: help} of a dataclass and its bases, the help text tyro prints for each option (docstrings under
    the fields first, the nearest class first, then comments). tyro's own reader is private API
    (`tyro._docstrings`), so the option reference reads the source with the same rules."""
    bases = [c for c in cls.__mro__ if c.__module__ != "builtins"]
    out: dict[str, str] = {}
    for part in (1, 0):  # comments, then docstrings over them
        for klass in reversed(bases):
            out.update(_field_help(klass)[part])
    return out


def option_rows(
    cls: Any,
    style: str = "command",
    prefix: str = "",
    default: Any = None,
    skip: frozenset[str] = frozenset(),
) -> list[list[str]]:
    """[option, type, default, help] for every field of an options dataclass, nested sections flattened
    (docs/cli.md is generated from these rows, so the reference is what the parser parses); `skip`: top-level
    fields to leave out (those a base class's table already lists)."""
    hints = typing.get_type_hints(cls, include_extras=True)
    rows: list[list[str]] = []
    for f in dataclasses.fields(cls):
        if not f.init or f.name in skip:
            continue
        hint = hints[f.name]
        value = (
            getattr(default, f.name)
            if default is not None
            else (
                f.default
                if f.default is not dataclasses.MISSING
                else (
                    f.default_factory()
                    if f.default_factory is not dataclasses.MISSING
                    else dataclasses.MISSING
                )
            )
        )
        base = typing.get_args(hint)[0] if typing.get_origin(hint) is Annotated else hint
        if isinstance(base, type) and dataclasses.is_dataclass(base):
            rows += option_rows(
                base, style, f"{prefix}{f.name}.", value if value is not dataclasses.MISSING else None
            )
            continue
        positional = any(m is tyro.conf.Positional for m in getattr(hint, "__metadata__", ())) or (
            tyro.conf.Positional in getattr(hint, "__metadata__", ())
        )
        name = f.name if style == "config" else f.name.replace("_", "-")
        metavar = next(
            (m.metavar for m in getattr(hint, "__metadata__", ()) if getattr(m, "metavar", None)), None
        )
        option = (metavar or name.upper()) if positional else f"--{prefix}{name}"
        if value is dataclasses.MISSING:
            shown = "required"
        elif base is bool and style == "command":
            shown = "on" if value else "off"
        elif isinstance(value, tuple | list):
            shown = " ".join(str(v) for v in value) or "(none)"
        else:
            shown = "None" if value is None else str(value)
        kind = "switch" if base is bool and style == "command" else _type_text(hint)
        text = " ".join(_help_of(cls, f.name, hint).split())
        rows.append(
            [f"`{option}`", kind, f"`{shown}`" if shown not in ("required", "on", "off") else shown, text]
        )
    return rows
