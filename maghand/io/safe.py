"""One safe reader for the text files and attributes maghand reads: YAML configurations, JSON profiles and
metadata, JSON in HDF5 attributes.

Every file read here may come from elsewhere (a downloaded model, a colleague's profile), so each read is
bounded: the file's size (:data:`MAX_TEXT_BYTES`), its nesting depth (:data:`MAX_DEPTH`), the number of
values YAML aliases may expand to (:data:`MAX_YAML_VALUES`; a 500-byte file of nested aliases otherwise
expands to gigabytes), and the digits of an integer (:data:`MAX_INT_DIGITS`). A failure is an
:class:`UnsafeInputError` that names the file and what is wrong; values are quoted by :func:`quote`, a few
characters at most, never the whole expanded value.

PyYAML and the json module do the parsing; what is written here are only the bounds they lack (PyYAML
expands aliases without limit; both recurse without a depth bound of their own).
"""

from __future__ import annotations

from maghand.errors import MaghandError
import json
import reprlib
from pathlib import Path

import yaml

#: Largest configuration, profile or metadata file read, bytes (the shipped ones are under 20 kB).
MAX_TEXT_BYTES = 4 << 20
#: Deepest nesting of mappings and lists accepted (the shipped files nest 4 levels).
MAX_DEPTH = 32
#: Most values (scalars, lists and mappings, aliases expanded) one YAML document may hold.
MAX_YAML_VALUES = 100_000
#: Most digits of an integer in a JSON or YAML file (a 64-bit integer has 20).
MAX_INT_DIGITS = 24


class UnsafeInputError(MaghandError, ValueError):
    """A file or attribute that cannot be read safely: too large, too deep, not UTF-8, malformed; the message names
    the source."""


def quote(value, limit: int = 40) -> str:
    """``repr(value)`` cut to ``limit`` characters (error messages never print a whole hostile value)."""
    if isinstance(value, (dict, list)):  # a short one whole, a long one by its size (never expanded in full)
        text = reprlib.repr(value)
        return text if len(text) <= limit and "..." not in text else _short_container(value)
    if isinstance(value, int) and not isinstance(value, bool) and abs(value).bit_length() > 80:
        return f"<an integer of about {int(abs(value).bit_length() * 0.30103) + 1} digits>"  # repr may refuse it
    text = repr(value[: limit + 2]) if isinstance(value, (str, bytes)) else repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _short_container(value) -> str:
    kind, n = ("a mapping", len(value)) if isinstance(value, dict) else ("a list", len(value))
    return f"<{kind} of {n} item{'s' if n != 1 else ''}>"


def read_text(path: str | Path, what: str = "file", max_bytes: int = MAX_TEXT_BYTES) -> str:
    """The UTF-8 text of ``path``; UnsafeInputError when it is missing, a directory, too large or not UTF-8."""
    path = Path(path)
    if path.is_dir():
        raise UnsafeInputError(f"{path}: is a directory, not a {what}")
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise UnsafeInputError(f"{path}: no such {what}") from None
    except OSError as err:
        raise UnsafeInputError(f"{path}: cannot read the {what} ({err.strerror})") from None
    import stat

    if not stat.S_ISREG(path.stat().st_mode):  # a FIFO or a device would block the read, or never end
        raise UnsafeInputError(f"{path}: not a regular file; a {what} is a file")
    if size > max_bytes:
        raise UnsafeInputError(f"{path}: {size} bytes; a {what} is at most {max_bytes} bytes")
    try:
        return path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as err:
        raise UnsafeInputError(f"{path}: not UTF-8 text (byte {err.start}); a {what} is a text file") from None
    except OSError as err:
        raise UnsafeInputError(f"{path}: cannot read the {what} ({err.strerror})") from None


def _bounded_int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_INT_DIGITS:
        raise ValueError(f"an integer of {len(text.lstrip('-'))} digits (at most {MAX_INT_DIGITS})")
    return int(text)


def check_depth(value, source: str, max_depth: int = MAX_DEPTH) -> None:
    """UnsafeInputError when mappings and lists in ``value`` nest deeper than ``max_depth`` (walked without
    recursion, so the check itself cannot overflow the stack)."""
    stack = [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, (dict, list)):
            if depth > max_depth:
                raise UnsafeInputError(f"{source}: nested deeper than {max_depth} levels")
            children = item.values() if isinstance(item, dict) else item
            stack.extend((child, depth + 1) for child in children)


def parse_json(text: str, source: str, max_depth: int = MAX_DEPTH):
    """The value of a JSON text, bounded in depth and integer size; UnsafeInputError names ``source``."""
    try:
        value = json.loads(text, parse_int=_bounded_int)
    except RecursionError:
        raise UnsafeInputError(f"{source}: nested deeper than {max_depth} levels") from None
    except json.JSONDecodeError as err:
        raise UnsafeInputError(
            f"{source}: not valid JSON ({err.msg} at line {err.lineno} column {err.colno})"
        ) from None
    except ValueError as err:
        raise UnsafeInputError(f"{source}: {err}") from None
    check_depth(value, source, max_depth)
    return value


def read_json(path: str | Path, what: str = "JSON file", max_depth: int = MAX_DEPTH):
    """The value of a JSON file (see :func:`read_text`, :func:`parse_json`)."""
    return parse_json(read_text(path, what), str(path), max_depth)


class _BoundedLoader(yaml.SafeLoader):
    """PyYAML's safe loader with integers bounded in digits."""


def _construct_int(loader, node):
    value = loader.construct_scalar(node)
    _bounded_int(str(value).replace("_", "").lstrip("+"))
    return yaml.SafeLoader.construct_yaml_int(loader, node)


_BoundedLoader.add_constructor("tag:yaml.org,2002:int", _construct_int)


def _expanded_size(root, source: str, max_values: int, max_depth: int) -> None:
    """UnsafeInputError when the node graph, aliases expanded, holds more than ``max_values`` values, nests
    deeper than ``max_depth`` or refers to itself. An alias is the same node object as its anchor, so the
    expanded size of each node is computed once (memoised), in time linear in the file."""
    sizes: dict[int, int] = {}
    on_path: set[int] = set()
    stack = [(root, 1, False)]
    while stack:
        node, depth, done = stack.pop()
        key = id(node)
        if done:
            on_path.discard(key)
            children = _children(node)
            sizes[key] = 1 + sum(sizes[id(child)] for child in children)
            if sizes[key] > max_values:
                raise UnsafeInputError(f"{source}: expands to more than {max_values} values (nested aliases)")
            continue
        if key in sizes:
            continue
        if key in on_path:
            raise UnsafeInputError(f"{source}: an alias refers to a value that contains it")
        if depth > max_depth:
            raise UnsafeInputError(f"{source}: nested deeper than {max_depth} levels")
        on_path.add(key)
        stack.append((node, depth, True))
        stack.extend((child, depth + 1, False) for child in _children(node) if id(child) not in sizes)


def _children(node) -> list:
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    if isinstance(node, yaml.MappingNode):
        return [part for pair in node.value for part in pair]
    return []


def parse_yaml(text: str, source: str, max_values: int = MAX_YAML_VALUES, max_depth: int = MAX_DEPTH):
    """The value of a one-document YAML text (safe tags only), bounded in expanded size, depth and integers."""
    try:  # the reader checks the characters as it is made: a control character is a YAMLError here already
        loader = _BoundedLoader(text)
    except yaml.YAMLError as err:
        raise UnsafeInputError(f"{source}: not valid YAML ({str(err).splitlines()[0][:80]})") from None
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _expanded_size(node, source, max_values, max_depth)
        return loader.construct_document(node)
    except UnsafeInputError:
        raise
    except RecursionError:
        raise UnsafeInputError(f"{source}: nested deeper than {max_depth} levels") from None
    except yaml.YAMLError as err:
        where = getattr(err, "problem_mark", None)
        at = f" at line {where.line + 1} column {where.column + 1}" if where is not None else ""
        problem = getattr(err, "problem", None) or str(err).splitlines()[0]
        raise UnsafeInputError(f"{source}: not valid YAML ({str(problem)[:80]}{at})") from None
    except ValueError as err:
        raise UnsafeInputError(f"{source}: {err}") from None
    finally:
        loader.dispose()


def read_yaml(path: str | Path, what: str = "configuration file"):
    """The value of a YAML file (see :func:`read_text`, :func:`parse_yaml`)."""
    return parse_yaml(read_text(path, what), str(path))
