"""The one CLI library (common/typed_cli.py) and the option reference generated from it (docs/cli.md)."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from typing import Annotated

import pytest
import tyro
from conftest import REPO

from common.exitcodes import BAD_INPUT
from common.typed_cli import (
    POSITIVE_INT,
    CliError,
    check_ranges,
    choice,
    field_docstrings,
    option_rows,
    parse,
    parse_known,
    ranged,
)


@dataclasses.dataclass
class Section:
    depth: POSITIVE_INT = 2
    """layers"""


@dataclasses.dataclass
class Opts:
    """A command for the tests."""

    inputs: Annotated[tuple[str, ...], tyro.conf.Positional, tyro.conf.arg(metavar="IN...")]
    """input files"""
    out: str
    """output folder"""
    rate: ranged(float, 0.0, 1.0) = 0.5
    """a fraction"""
    limit: ranged(int, 1, optional=True) = None
    """at most N"""
    fast: bool = False
    """a switch"""
    section: Section = dataclasses.field(default_factory=Section)

    def __post_init__(self) -> None:
        check_ranges(self)
        if self.out == "forbidden":
            raise ValueError("--out forbidden: pick another folder")


def test_command_style_parses_kebab_and_underscore_options_switches_and_positionals():
    o = parse(
        Opts, ["a", "b", "--out", "o", "--rate=0.25", "--limit", "None", "--fast", "--section.depth", "3"]
    )
    assert o == Opts(("a", "b"), "o", 0.25, None, True, Section(3))
    assert parse(Opts, ["a", "--out=o", "--limit", "4"]).limit == 4
    assert parse(Opts, ["a", "--out=o", "--rate", "1"]).rate == 1.0


@pytest.mark.parametrize(
    "argv, words",
    [
        (["a", "--out", "o", "--rate", "1.5"], "--rate: 1.5 is out of range: must be in [0.0, 1.0]"),
        (["a", "--out", "o", "--rate", "nan"], "--rate: 'nan' is not a finite number"),
        (["a", "--out", "o", "--limit", "0"], "--limit: 0 is out of range: must be >= 1"),
        (["a", "--out", "o", "--limit", "x"], "--limit: 'x' is not an integer"),
        (["a", "--out", "o", "--section.depth", "0"], "--section.depth: 0 is out of range"),
        (["a", "--out", "o", "--rat", "1"], "--rat: no such option (options: --inputs, --out, --rate,"),
        (["a", "--out", "forbidden"], "--out forbidden: pick another folder"),
        (["a"], "--out"),
    ],
)
def test_bad_command_lines_name_the_option(argv, words, capsys):
    with pytest.raises(CliError) as e:
        parse(Opts, argv, quiet=True)
    assert words in str(e.value)
    with pytest.raises(SystemExit) as exit_:  # the same, reported: "error: ..." on stderr, exit 2
        parse(Opts, argv, prog="opts")
    assert exit_.value.code == BAD_INPUT
    err = capsys.readouterr().err
    assert err.startswith("error: ") and words in " ".join(err.split()) and "opts --help" in err


def test_config_style_booleans_take_values_and_unknown_fields_list_the_section():
    @dataclasses.dataclass
    class Cfg:
        flag: bool = False
        section: Section = dataclasses.field(default_factory=Section)

    for text, value in (("true", True), ("yes", True), ("1", True), ("False", False), ("off", False)):
        assert parse(Cfg, [f"--flag={text}"], style="config").flag is value
    with pytest.raises(CliError, match="--flag: 'maybe' is not a bool"):
        parse(Cfg, ["--flag=maybe"], style="config", quiet=True)
    with pytest.raises(
        CliError, match=r"--section.width: Section has no field 'width' \(section section; fields: depth\)"
    ):
        parse(Cfg, ["--section.width=3"], style="config", quiet=True)
    with pytest.raises(CliError, match="--section is a section; set one of its fields"):
        parse(Cfg, ["--section=3"], style="config", quiet=True)


def test_ranges_are_checked_when_options_are_built_in_code_too():
    with pytest.raises(ValueError, match="--rate: 2.0 is out of range"):
        Opts(("a",), "o", rate=2.0)
    with pytest.raises(ValueError, match="--section.depth|--depth: 0 is out of range"):
        check_ranges(Section(0))
    from pipeline.cache import CacheOptions

    with pytest.raises(ValueError, match="--pool: 0 is out of range: must be >= 1"):
        CacheOptions("ds", pool=0)


def test_option_rows_are_the_parsed_fields():
    rows = {r[0]: r[1:] for r in option_rows(Opts)}
    assert rows["`IN...`"] == ["str ...", "required", "input files"]
    assert rows["`--rate`"] == ["float in [0.0, 1.0]", "`0.5`", "a fraction"]
    assert rows["`--limit`"] == ["int >= 1 or None", "`None`", "at most N"]
    assert rows["`--fast`"] == ["switch", "off", "a switch"]
    assert rows["`--section.depth`"] == ["int >= 1", "`2`", "layers"]


@dataclasses.dataclass
class Launcher:
    recipe: choice(["small", "large"], "recipe") = "small"
    """which recipe"""
    dry_run: bool = False


def test_parse_known_takes_its_options_and_leaves_the_rest_in_order():
    argv = ["--section.depth=3", "--recipe", "large", "--data.roots", "a", "b", "--dry-run", "-h"]
    launcher, rest = parse_known(Launcher, argv, quiet=True)
    assert launcher == Launcher("large", True)
    assert rest == [
        "--section.depth=3",
        "--data.roots",
        "a",
        "b",
        "-h",
    ]  # no help of its own: -h is the rest's
    with pytest.raises(CliError, match="--recipe: 'huge': unknown recipe; known: small, large"):
        parse_known(Launcher, ["--recipe=huge"], quiet=True)


@dataclasses.dataclass
class Commented:
    a: int = 1  # on a's line
    # above b and c,
    # two lines
    b: int = 2
    c: int = 3
    #: above d only
    d: int = 4
    e: int = 5

    f: int = 6  # on f's line
    """under f (a docstring wins over a comment)"""


@dataclasses.dataclass
class Derived(Commented):
    c: int = 7
    """c redefined"""


def test_field_help_follows_the_parsers_rules():
    expected = {"a": "on a's line", "b": "above b and c, two lines", "c": "above b and c, two lines"}
    expected |= {"d": "above d only", "f": "under f (a docstring wins over a comment)"}
    assert field_docstrings(Commented) == expected
    assert field_docstrings(Derived) == expected | {"c": "c redefined"}


def test_docs_cli_md_is_generated_from_the_parsers():
    """docs/cli.md's option reference equals a fresh render (scripts/cli_docs.py --check), and the render holds
    every option of the commands it documents."""
    proc = subprocess.run(
        [sys.executable, str(REPO / "scripts" / "cli_docs.py"), "--check"], capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr
    import cli_docs

    text = cli_docs.render()
    from sim_eval.run import EvalOptions

    for f in dataclasses.fields(EvalOptions):
        if f.init:
            assert f"`--{f.name.replace('_', '-')}`" in text
    assert "`--model.world_model.depth`" in text and "`--data.roots`" in text
