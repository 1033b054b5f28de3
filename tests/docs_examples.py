"""The documented examples as they are when the tests run: the Python and shell blocks of README.md and docs/*.md,
the example lines of every ``--help``, each shell command as an argv, and the parser its own entry point builds.

Nothing here lists today's commands: the pages are globbed, the subcommands read from maghand.cli.COMMANDS, the
scripts found by their ``if __name__ == "__main__"``, and a command's parser is the one its ``main`` builds
(``ArgumentParser.parse_args`` is intercepted, so that ``main`` stops as soon as its options are parsed).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import inspect
import io
import re
import shlex
from dataclasses import dataclass
from pathlib import Path
from unittest import mock

ROOT = Path(__file__).resolve().parents[1]

#: Fenced blocks whose lines are shell commands (``console``: only the lines after a ``$`` prompt).
SHELL = ("bash", "sh", "shell", "console")
FENCE = re.compile(r"^```\s*(\S*)")
SNIPPET = re.compile(r"```(?:python|py)\n(.*?)```", re.S)
#: Words that end a command: what follows is another command (run, or skipped, on its own).
OPERATORS = {";", "&", "&&", "|", "||", "|&"}
#: Redirections: the word after one is a file, not an option (``>``: the command's standard output).
REDIRECTS = {">", ">>", "<", "2>", "&>"}
#: A placeholder the reader replaces (``T``, ``$T``, ``N`` of /dev/pts/N is inside a word and left alone): a
#: single capital letter or a shell variable, which the check replaces by ``1`` (a number, and a valid name).
PLACEHOLDER = re.compile(r"^(\$\{?\w+\}?|[A-Z])$")


def pages() -> list[Path]:
    """README.md and every page of docs/."""
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def blocks(page: Path) -> list[tuple[str, int, list[str]]]:
    """A page's fenced blocks: (language, line number of the first line inside, lines)."""
    found, lines, i = [], page.read_text().splitlines(), 0
    while i < len(lines):
        fence = FENCE.match(lines[i])
        if not fence:
            i += 1
            continue
        end = next((j for j in range(i + 1, len(lines)) if lines[j].startswith("```")), len(lines))
        found.append((fence.group(1).lower(), i + 2, lines[i + 1 : end]))
        i = end + 1
    return found


def snippets(page: str, *words: str) -> list[str]:
    """The Python blocks of a page that hold every one of ``words``."""
    blocks_ = SNIPPET.findall((ROOT / page).read_text())
    found = [b for b in blocks_ if all(w in b for w in words)]
    assert found, f"{page}: no Python block with {words}"
    return found


@dataclass(frozen=True)
class Example:
    """One documented shell command: where it is written, as written, and its words from the program on."""

    where: str  # "docs/live.md:4", "maghand live --help, line 12"
    text: str
    argv: tuple[str, ...]
    stdout: str | None  # the file a ``>`` sends its output to
    block: str  # the block (or help text) it belongs to: later commands of a block may read what earlier wrote

    def __str__(self) -> str:
        return f"{self.where}: {self.text}"


def joined(lines: list[str], first: int, console: bool = False):
    """(line number, command) of shell lines, backslash continuations joined, comment-only lines left out."""
    pending, start = "", first
    for number, line in enumerate(lines, first):
        if console and not pending:
            if not line.lstrip().startswith("$ "):
                continue
            line = line.lstrip()[2:]
        if not pending:
            start = number
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        text = (pending + line).strip()
        pending = ""
        if text and not text.startswith("#"):
            yield start, text


def commands(text: str) -> list[tuple[list[str], str | None]]:
    """The simple commands of a shell line, each as (words, file its standard output goes to): split at ``;``
    ``&`` ``&&`` ``|`` ``||`` and around ``$( )``, with redirections and leading ``NAME=value`` assignments left
    out and placeholders replaced (see PLACEHOLDER). A ``(`` or ``)`` elsewhere stays a word (prose in a command
    line is an error a reader would meet)."""
    lexer = shlex.shlex(text, posix=True, punctuation_chars=True)
    lexer.whitespace_split, lexer.commenters = True, "#"
    found: list[tuple[list[str], str | None]] = [([], None)]
    words, substitution, i = list(lexer), 0, 0
    while i < len(words):
        word, after, argv = words[i], words[i + 1] if i + 1 < len(words) else None, found[-1][0]
        i += 1
        if word in OPERATORS or (word == ")" and substitution):
            substitution -= word == ")"
            found.append(([], None))
        elif word.endswith("$") and after == "(":  # ``T=$(...)`` lexes as ``T=$``, ``(``
            substitution, i = substitution + 1, i + 1
            found.append(([], None))
        elif word in REDIRECTS:
            i += 1
            if word in (">", ">>"):
                found[-1] = (argv, after)
        elif not argv and re.match(r"^\w+=", word):
            continue
        else:
            argv.append("1" if PLACEHOLDER.match(word) else word)
    return [(argv, stdout) for argv, stdout in found if argv]


def shell_examples(where: str, block: str, lines: list[str], first: int, console: bool = False) -> list[Example]:
    return [
        Example(f"{where}:{number}" if first else f"{where}, line {number}", text, tuple(argv), stdout, block)
        for number, text in joined(lines, first or 1, console)
        for argv, stdout in commands(text)
    ]


def page_examples() -> list[Example]:
    """Every command of every shell block of the pages."""
    found = []
    for page in pages():
        name = str(page.relative_to(ROOT))
        for lang, first, lines in blocks(page):
            if lang in SHELL:
                found += shell_examples(name, f"{name}:{first}", lines, first, lang == "console")
    return found


#: A command named in a page's prose: `maghand ...` or `python ...` in backquotes.
INLINE = re.compile(r"`((?:maghand|python3?) [^`]+)`")


def inline_examples() -> list[Example]:
    """Every command named in backquotes in the pages' prose (outside fenced blocks): often a fragment
    (``maghand live --record``) or a synopsis (``[--lag N]``), so that only its program and options are checked."""
    return [e for page in pages() for e in inline_examples_of(page.read_text(), str(page.relative_to(ROOT)))]


def inline_examples_of(text: str, name: str = "text") -> list[Example]:
    found, fenced = [], False
    for number, line in enumerate(text.splitlines(), 1):
        fenced ^= line.startswith("```")
        for command in [] if fenced or line.startswith("```") else INLINE.findall(line):
            words = tuple(command.replace("[", " ").replace("]", " ").split())
            found.append(Example(f"{name}:{number}", command, words, None, f"{name}:{number}"))
    return found


# Entry points --------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Entry:
    """A command's entry point: its ``main`` and the options given to it."""

    name: str  # "maghand live", "python reproduce/train.py", "python -m maghand.record.rig"
    main: object
    args: tuple[str, ...]

    def call(self, args=None):
        args = list(self.args if args is None else args)
        if "prog" in inspect.signature(self.main).parameters:
            return self.main(args, prog=self.name)
        return self.main(args)


def script(path: Path):
    """The module of a script file, imported under a name of its own (its ``__main__`` block does not run)."""
    spec = importlib.util.spec_from_file_location(f"docs_script_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def python_module(name: str):
    module = importlib.import_module(name)
    if not hasattr(module, "main") and hasattr(module, "__path__"):
        module = importlib.import_module(f"{name}.__main__")
    return module


def entry(argv: tuple[str, ...]) -> Entry | None:
    """The entry point of a maghand command (``maghand ...``, ``python SCRIPT ...``, ``python -m maghand...``),
    or None for any other program (pip, git, ruff, pytest, mypy, export, cd, ``python -c``...).

    Raises LookupError for a maghand command that names no subcommand, script or module there is."""
    from maghand.cli import COMMANDS

    if argv[0] == "maghand":
        if len(argv) < 2 or argv[1].startswith("-"):
            from maghand import cli

            return Entry("maghand", lambda args: cli.build_parser().parse_args(args), argv[1:])
        if argv[1] not in COMMANDS:
            raise LookupError(f"no subcommand '{argv[1]}' (maghand.cli.COMMANDS: {', '.join(COMMANDS)})")
        module = importlib.import_module(COMMANDS[argv[1]][0])
        return Entry(f"maghand {argv[1]}", module.main, argv[2:])
    if not re.match(r"^python(3(\.\d+)?)?$", argv[0]) or len(argv) < 2:
        return None
    if argv[1] == "-m" and len(argv) > 2 and argv[2].split(".")[0] == "maghand":
        try:
            module = python_module(argv[2])
        except ModuleNotFoundError as err:
            if not argv[2].startswith(str(err.name)):
                raise
            raise LookupError(f"no module {argv[2]}") from err
        if not hasattr(module, "main"):
            raise LookupError(f"{argv[2]} has no main()")
        return Entry(f"python -m {argv[2]}", module.main, argv[3:])
    if argv[1].endswith(".py"):
        path = ROOT / argv[1]
        if not path.is_file():
            raise LookupError(f"no script {argv[1]}")
        return Entry(f"python {argv[1]}", script(path).main, argv[2:])
    return None


class Parsed(BaseException):
    """Raised by the intercepted ``parse_args``: the parser ``main`` built, and what it parsed (None: not asked).
    Not an Exception, so that a ``main``'s ``except Exception`` lets it through."""

    def __init__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace | None):
        super().__init__(parser.prog)
        self.parser, self.namespace = parser, namespace


@contextlib.contextmanager
def intercepted(parse: bool = True):
    """The first ``ArgumentParser.parse_args`` (or ``parse_known_args``) a ``main`` calls raises Parsed: after
    parsing (``parse``) or at once, so that ``main`` goes no further than its options. The calls argparse makes
    inside (a subcommand's parser, parse_args' own parse_known_args) parse as usual."""
    parse_args, parse_known_args = argparse.ArgumentParser.parse_args, argparse.ArgumentParser.parse_known_args
    depth = 0

    def outermost(method, parsed):
        def call(self, args=None, namespace=None):
            nonlocal depth
            if depth:
                return method(self, args, namespace)
            if not parse:
                raise Parsed(self, None)
            depth += 1
            try:
                result = method(self, args, namespace)
            finally:
                depth -= 1
            raise Parsed(self, parsed(result))

        return call

    with (
        mock.patch.object(argparse.ArgumentParser, "parse_args", outermost(parse_args, lambda ns: ns)),
        mock.patch.object(argparse.ArgumentParser, "parse_known_args", outermost(parse_known_args, lambda r: r[0])),
    ):
        yield


class DocError(Exception):
    """A documented command its parser refuses: argparse's own message."""


def parse(example: Example) -> tuple[Entry, argparse.Namespace | None] | None:
    """The example parsed by its command's own parser (None: not a maghand command); DocError where refused."""
    try:
        found = entry(example.argv)
    except LookupError as err:
        raise DocError(str(err)) from None
    if found is None:
        return None
    stderr = io.StringIO()
    with intercepted(), contextlib.redirect_stderr(stderr), contextlib.redirect_stdout(io.StringIO()):
        try:
            found.call()
        except Parsed as parsed:
            return found, parsed.namespace
        except SystemExit as stop:
            if stop.code in (0, None):  # --help, --version
                return found, None
            raise DocError((stderr.getvalue().strip().splitlines() or [f"exit {stop.code}"])[-1]) from None
    raise DocError(f"{found.name}: main() returned without ArgumentParser.parse_args")


def parser_of(found: Entry) -> argparse.ArgumentParser:
    """The parser an entry point's ``main`` builds, without parsing anything."""
    if found.name == "maghand":
        from maghand import cli

        return cli.build_parser()
    with intercepted(parse=False):
        try:
            found.call([])
        except Parsed as parsed:
            return parsed.parser
    raise AssertionError(f"{found.name}: main() returned without ArgumentParser.parse_args")


def scripts() -> list[str]:
    """Every script and ``python -m`` module of the checkout with a ``main`` run as ``__main__``, but for the
    modules of maghand's subcommands (their help is ``maghand SUBCOMMAND --help``)."""
    from maghand.cli import COMMANDS

    subcommands = {"maghand.cli", *(module.removesuffix(".__main__") for module, _ in COMMANDS.values())}
    found = []
    for path in sorted([*ROOT.glob("reproduce/*.py"), *ROOT.glob("maghand/**/*.py")]):
        text = path.read_text()
        if "def main(" not in text or 'if __name__ == "__main__"' not in text:
            continue
        rel = path.relative_to(ROOT)
        if rel.parts[0] == "reproduce":
            found.append(f"python {rel.as_posix()}")
            continue
        module = ".".join(rel.with_suffix("").parts).removesuffix(".__main__").removesuffix(".__init__")
        if module not in subcommands:
            found.append(f"python -m {module}")
    return found


def helps() -> list[str]:
    """Every command whose ``--help`` the examples come from: maghand, each subcommand, each script."""
    from maghand.cli import COMMANDS

    return ["maghand", *(f"maghand {name}" for name in COMMANDS), *scripts()]


def source_file(command: str) -> Path:
    """The file that holds a command's help text (its module), found without importing it."""
    from maghand.cli import COMMANDS

    words = command.split()
    if words[0] == "python" and words[1].endswith(".py"):
        return ROOT / words[1]
    module = words[2] if words[0] == "python" else COMMANDS[words[1]][0] if len(words) > 1 else "maghand.cli"
    return Path(importlib.util.find_spec(module).origin)


EXAMPLE_LINE = re.compile(r"^\s*(maghand|python3?)\s")


def help_examples(command: str) -> list[Example]:
    """The example lines of a command's ``--help`` (description and epilog): lines that begin with ``maghand`` or
    ``python``, as argparse shows them."""
    found = entry(tuple(command.split()))
    text = parser_of(found).format_help()
    lines = [line if EXAMPLE_LINE.match(line) else "" for line in text.splitlines()]
    return shell_examples(f"{command} --help", f"{command} --help", lines, 0)


def subparser(parser: argparse.ArgumentParser, words) -> argparse.ArgumentParser:
    """The parser of the subcommand ``words`` name (``record client``), or ``parser`` itself."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            chosen = next((w for w in words if not w.startswith("-") and w in action.choices), None)
            if chosen is not None:
                return subparser(action.choices[chosen], words[words.index(chosen) + 1 :])
    return parser


def unknown_options(example: Example) -> list[str]:
    """The options a command named in prose gives that its parser does not have (DocError: no such command;
    an empty list for other programs). Without options, the command need only exist (nothing is imported)."""
    from maghand.cli import COMMANDS

    argv = example.argv
    options = [w.split("=")[0] for w in argv if re.match(r"^--?[A-Za-z]", w) and w not in ("-m", "-c")]
    if argv[0] == "maghand" and len(argv) > 1 and re.match(r"^[A-Z][A-Z_]*$", argv[1]):
        return []  # maghand SUBCOMMAND --help: a placeholder for the subcommand
    if not options:
        if argv[0] == "maghand" and len(argv) > 1 and argv[1] not in COMMANDS:
            raise DocError(f"no subcommand '{argv[1]}'")
        if re.match(r"^python3?$", argv[0]) and len(argv) > 1 and argv[1].endswith(".py"):
            if not (ROOT / argv[1]).is_file():
                raise DocError(f"no script {argv[1]}")
        if argv[:2] == ("python", "-m") and len(argv) > 2 and argv[2].split(".")[0] == "maghand":
            if importlib.util.find_spec(argv[2]) is None:
                raise DocError(f"no module {argv[2]}")
        return []
    try:
        found = entry(argv)
    except LookupError as err:
        raise DocError(str(err)) from None
    if found is None:
        return []
    parser = subparser(parser_of(found), list(found.args))
    return [o for o in options if o not in parser._option_string_actions]
