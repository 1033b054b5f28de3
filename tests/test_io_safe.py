"""The one safe reader (maghand.io.safe): bounds at their boundaries, and messages that quote a few characters."""

import inspect
import json

import pytest

from maghand.io import safe
from maghand.io.safe import UnsafeInputError, parse_json, parse_yaml, quote, read_json, read_text


def nested(depth: int) -> str:
    return "[" * depth + "]" * depth


def test_nesting_is_accepted_up_to_max_depth_and_refused_one_beyond():
    assert parse_json(nested(safe.MAX_DEPTH), "s") is not None
    assert parse_yaml(nested(safe.MAX_DEPTH), "s") is not None
    for parse in (parse_json, parse_yaml):
        with pytest.raises(UnsafeInputError, match="nested deeper than"):
            parse(nested(safe.MAX_DEPTH + 1), "s")
    with pytest.raises(UnsafeInputError, match="nested deeper than"):  # far beyond the interpreter's recursion
        parse_json(nested(100_000), "s")


def test_integers_are_bounded_in_digits_not_in_value():
    limit = safe.MAX_INT_DIGITS
    assert parse_json("9" * limit, "s") == int("9" * limit)
    assert parse_json("-" + "9" * limit, "s") == -int("9" * limit)
    assert parse_yaml(f"a: {'9' * limit}", "s") == {"a": int("9" * limit)}
    for parse, text in ((parse_json, "9" * (limit + 1)), (parse_yaml, f"a: {'9' * (limit + 1)}")):
        with pytest.raises(UnsafeInputError, match=f"an integer of {limit + 1} digits"):
            parse(text, "s")


def test_alias_expansion_is_counted_with_repetition_and_bounded():
    """Nine anchors of nine aliases each: 9^9 values from a few hundred bytes; a single repeated alias is fine."""
    fine = "a: &a [1, 2, 3]\nb: [*a, *a, *a]\n"
    assert parse_yaml(fine, "s") == {"a": [1, 2, 3], "b": [[1, 2, 3]] * 3}
    levels = ["l0: &l0 [" + ", ".join(["x"] * 9) + "]"]
    levels += [f"l{k}: &l{k} [" + ", ".join([f"*l{k - 1}"] * 9) + "]" for k in range(1, 9)]
    with pytest.raises(UnsafeInputError, match="expands to more than"):
        parse_yaml("\n".join(levels), "s")
    # exactly at the bound: the mapping, its key, the list and max_values - 3 scalars in it; the bound checked
    # at 1000 values (a list of MAX_YAML_VALUES, the default, took PyYAML seconds to parse, twice)
    assert inspect.signature(parse_yaml).parameters["max_values"].default == safe.MAX_YAML_VALUES
    n = 1000 - 3
    assert len(parse_yaml("a: [" + ",".join(["1"] * n) + "]", "s", max_values=1000)["a"]) == n
    with pytest.raises(UnsafeInputError, match="expands to more than"):
        parse_yaml("a: [" + ",".join(["1"] * (n + 1)) + "]", "s", max_values=1000)


def test_read_text_refuses_directories_missing_large_and_binary_files(tmp_path, monkeypatch):
    with pytest.raises(UnsafeInputError, match="is a directory"):
        read_text(tmp_path, "profile")
    with pytest.raises(UnsafeInputError, match="no such profile"):
        read_text(tmp_path / "none.json", "profile")
    path = tmp_path / "f.json"
    path.write_bytes(b'{"a": "\xff"}')
    with pytest.raises(UnsafeInputError, match=r"not UTF-8 text \(byte 7\)"):
        read_json(path)
    monkeypatch.setattr(safe, "MAX_TEXT_BYTES", 10)
    path.write_text('{"a": 123}')  # 10 bytes: at the limit
    assert read_text(path, max_bytes=safe.MAX_TEXT_BYTES) == '{"a": 123}'
    path.write_text('{"a": 1234}')
    with pytest.raises(UnsafeInputError, match="11 bytes; a file is at most 10 bytes"):
        read_text(path, max_bytes=safe.MAX_TEXT_BYTES)


def test_quote_keeps_short_values_whole_and_cuts_long_ones():
    assert quote([-1.0, 2.0]) == "[-1.0, 2.0]"
    assert quote(list(range(100))) == "<a list of 100 items>"
    assert quote({"k": 1}) == "{'k': 1}"
    assert quote({str(k): k for k in range(50)}) == "<a mapping of 50 items>"
    long = quote("x" * 10_000)
    assert len(long) == 40 and long.endswith("...")
    assert quote(10**400) == "<an integer of about 401 digits>"
    assert quote(3.5) == "3.5" and quote(None) == "None"


def test_json_errors_name_source_line_and_column():
    with pytest.raises(UnsafeInputError, match=r"^src: not valid JSON \(.* at line 2 column 1\)$"):
        parse_json('{"a": 1,\n}', "src")
    assert parse_json(json.dumps({"a": [1, {"b": None}]}), "src") == {"a": [1, {"b": None}]}


def test_an_empty_yaml_document_is_none_and_two_documents_are_refused():
    assert parse_yaml("", "s") is None and parse_yaml("# only a comment\n", "s") is None
    with pytest.raises(UnsafeInputError, match=r"^cfg.yaml: not valid YAML \(but found another document at line 2"):
        parse_yaml("a: 1\n---\nb: 2\n", "cfg.yaml")
    assert parse_yaml("a: {b: [1, {c: 2}]}", "s") == {"a": {"b": [1, {"c": 2}]}}


def test_json_mappings_nest_towards_the_depth_bound_like_lists():
    """Mappings within mappings, 32 deep, are read; 33 deep are refused; a list in a mapping counts as a level."""
    assert parse_json('{"a": ' * safe.MAX_DEPTH + "1" + "}" * safe.MAX_DEPTH, "s") is not None
    with pytest.raises(UnsafeInputError, match="nested deeper than 32 levels"):
        parse_json('{"a": ' * 33 + "1" + "}" * 33, "s")
    with pytest.raises(UnsafeInputError, match="nested deeper than 32 levels"):
        parse_json('{"a": ' * 32 + "[]" + "}" * 32, "s")
