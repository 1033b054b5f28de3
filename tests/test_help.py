"""Every subcommand's every option is explained in its --help, with its default shown (issue 34, part 8)."""

import argparse
import importlib

import pytest

from maghand.cli import COMMANDS, main


def parsers(prog: str, parser: argparse.ArgumentParser):
    """A parser and the parsers of its subcommands (``maghand record server``...), with their names."""
    yield prog, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                yield from parsers(f"{prog} {name}", child)


def every_parser():
    for name, (module, _) in COMMANDS.items():
        yield from parsers(f"maghand {name}", importlib.import_module(module).build_parser(f"maghand {name}"))


def options(parser: argparse.ArgumentParser):
    return [a for a in parser._actions if a.option_strings and not {"-h", "--version"} & set(a.option_strings)]


@pytest.mark.parametrize("prog,parser", list(every_parser()), ids=lambda p: p if isinstance(p, str) else "")
def test_every_option_has_help_and_shows_its_default(prog, parser):
    formatter = parser._get_formatter()
    for action in options(parser):
        name = "/".join(action.option_strings)
        assert action.help and action.help != argparse.SUPPRESS, f"{prog} {name}: no help text"
        shown = formatter._get_help_string(action) % {**vars(action), "prog": prog}
        if action.default not in (None, False, argparse.SUPPRESS):
            assert "default" in shown.lower(), f"{prog} {name}: default {action.default!r} not shown: {shown!r}"


def test_help_shows_a_default_in_argparse_words(capsys):
    with pytest.raises(SystemExit) as done:
        main(["emulate", "--help"])
    assert done.value.code == 0
    text = capsys.readouterr().out
    assert "(default: 498)" in text and "(default: 0.3)" in text  # --frames, --stall-s
    assert "(default: None)" not in text and "(default: False)" not in text


def test_a_default_the_help_states_in_words_is_not_repeated(capsys):
    with pytest.raises(SystemExit):
        main(["live", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(default: 3000000)" in text  # --baud: stated by the formatter
    assert "(default: 0)" not in text  # --lag: its help already states its default
