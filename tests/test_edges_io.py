"""The safe reader's quoting and messages and the timeline's regular grid at their edges (found by mutmut,
benchmarks/mutation.md): each against a value written out by hand."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from maghand.io import safe
from maghand.io.safe import UnsafeInputError, parse_json, parse_yaml, quote, read_json, read_text
from maghand.io.timeline import regular


def test_a_container_whose_short_form_is_exactly_the_limit_is_shown_whole():
    value = [10**9] * 3  # three 10-digit numbers, two ", " and the brackets: 36 characters
    assert quote(value, limit=36) == "[1000000000, 1000000000, 1000000000]"
    assert quote(value, limit=35) == "<a list of 3 items>"


def test_a_long_container_is_named_by_its_size_in_the_singular_and_plural():
    assert quote(["x" * 100]) == "<a list of 1 item>"
    assert quote(["x" * 100, "y"]) == "<a list of 2 items>"
    assert quote({"k": "x" * 100}) == "<a mapping of 1 item>"


def test_integers_up_to_80_bits_are_quoted_as_digits_and_longer_ones_by_their_size():
    assert quote(2**79) == str(2**79)  # 80 bits, 24 digits
    assert quote(2**80) == "<an integer of about 25 digits>"  # 81 bits: int(81 * log10(2)) + 1


def test_a_text_whose_repr_is_exactly_the_limit_is_shown_whole_one_longer_is_cut():
    assert quote("x" * 38) == "'" + "x" * 38 + "'"
    assert quote("x" * 39) == "'" + "x" * 36 + "..."


def test_only_the_shown_characters_of_a_long_text_are_quoted():
    """repr of the first limit + 2 characters (a hostile string is never quoted whole): a quote character after
    them does not change the quoting of what is shown, and a value whose own repr refuses is still quoted."""
    assert quote("x" * 42 + "'" + "x" * 10) == "'" + "x" * 36 + "..."

    class Hostile(str):
        def __repr__(self):
            raise RuntimeError("repr of the whole value")

    assert quote(Hostile("y" * 100)) == "'" + "y" * 36 + "..."


def test_read_text_names_the_path_when_a_stat_or_the_read_fails(tmp_path, monkeypatch):
    a_file = tmp_path / "a.txt"
    a_file.write_text("{}")
    under_a_file = a_file / "x.json"  # stat raises NotADirectoryError, an OSError other than FileNotFoundError
    with pytest.raises(UnsafeInputError, match=r"x\.json: cannot read the file \(Not a directory\)"):
        read_text(under_a_file)

    def refuse(self):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(Path, "read_bytes", refuse)
    with pytest.raises(UnsafeInputError, match=r"a\.txt: cannot read the notes \(Permission denied\)"):
        read_text(a_file, "notes")


def test_read_text_refuses_a_fifo_by_name(tmp_path):
    import os

    fifo = tmp_path / "pipe.json"
    os.mkfifo(fifo)
    with pytest.raises(UnsafeInputError, match=r"pipe\.json: not a regular file; a settings file is a file"):
        read_text(fifo, "settings file")


def test_read_json_names_the_file_and_its_kind_and_takes_the_depth_it_is_given(tmp_path):
    with pytest.raises(UnsafeInputError, match=r"missing\.json: no such JSON file$"):
        read_json(tmp_path / "missing.json")
    broken = tmp_path / "broken.json"
    broken.write_text("{")
    with pytest.raises(UnsafeInputError, match=r"^" + str(broken).replace(".", r"\.") + ": not valid JSON"):
        read_json(broken)
    deep = tmp_path / "deep.json"
    deep.write_text(json.dumps([[["x"]]]))  # three levels
    assert read_json(deep, max_depth=3) == [[["x"]]]
    with pytest.raises(UnsafeInputError, match=r"deep\.json"):
        read_json(deep, max_depth=2)


def test_regular_needs_two_finite_frames():
    assert regular(np.array([0.5])) is None
    period, slots = regular(np.array([0.5, 0.51]))
    assert period == pytest.approx(0.01, rel=1e-12) and slots.tolist() == [0, 1]
    assert regular(np.array([0.0, np.nan, 0.02])) is None


def test_regular_takes_the_period_from_the_first_and_last_frames_span_not_their_sum():
    """Jittered stamps of four frames 10 ms apart starting at 100 s: the median step (10.1 ms) rounds the span
    (30 ms) to 3 steps, so the period is the span over 3, exactly 10 ms; the sum of the first and last times,
    or a span from the second or second-last frame, gives another period."""
    times = np.array([100.0, 100.0104, 100.0199, 100.03])
    period, slots = regular(times)
    assert period == pytest.approx(0.03 / 3, rel=1e-9)
    assert slots.tolist() == [0, 1, 2, 3] and slots.dtype.kind == "i"  # slots index the grid (Timeline.on_grid)


def nested_mappings(depth: int) -> str:
    return '{"a": ' * depth + "1" + "}" * depth


def test_mappings_count_towards_the_depth_as_lists_do_and_the_message_names_the_source():
    assert parse_json(nested_mappings(safe.MAX_DEPTH), "cfg.json") is not None
    with pytest.raises(UnsafeInputError, match=rf"^cfg\.json: nested deeper than {safe.MAX_DEPTH} levels$"):
        parse_json(nested_mappings(safe.MAX_DEPTH + 1), "cfg.json")
    assert parse_json(nested_mappings(2), "s", max_depth=2) == {"a": {"a": 1}}
    with pytest.raises(UnsafeInputError, match=r"^s: nested deeper than 2 levels$"):
        parse_json(nested_mappings(3), "s", max_depth=2)


def test_a_yaml_integer_is_bounded_in_its_digits_without_its_sign_or_underscores():
    limit = safe.MAX_INT_DIGITS
    assert parse_yaml(f"a: +{'9' * limit}", "s") == {"a": int("9" * limit)}
    assert parse_yaml(f"a: {'9' * (limit - 1)}_9", "s") == {"a": int("9" * limit)}
    with pytest.raises(UnsafeInputError, match=f"an integer of {limit + 1} digits"):
        parse_yaml(f"a: +{'9' * (limit - 1)}_99", "s")


def test_a_yaml_alias_inside_its_own_anchor_is_refused_as_such_naming_the_source():
    with pytest.raises(UnsafeInputError, match=r"^cfg\.yaml: an alias refers to a value that contains it$"):
        parse_yaml("a: &a [1, *a]", "cfg.yaml")
    levels = ["l0: &l0 [" + ", ".join(["x"] * 9) + "]"]
    levels += [f"l{k}: &l{k} [" + ", ".join([f"*l{k - 1}"] * 9) + "]" for k in range(1, 9)]
    with pytest.raises(UnsafeInputError, match=r"^cfg\.yaml: expands to more than"):
        parse_yaml("\n".join(levels), "cfg.yaml")


def test_a_control_character_is_refused_with_the_readers_first_line_and_the_source():
    with pytest.raises(UnsafeInputError) as err:
        parse_yaml("a: \x07", "cfg.yaml")
    assert str(err.value) == (
        "cfg.yaml: not valid YAML (unacceptable character #x0007: special characters are not allowed)"
    )


def test_read_yaml_reads_a_file_and_names_it_and_its_kind_when_it_cannot(tmp_path):
    from maghand.io.safe import read_yaml

    good = tmp_path / "run.yaml"
    good.write_text("epochs: 3\nrate: 1.0e-3\n")
    assert read_yaml(good) == {"epochs": 3, "rate": 1.0e-3}
    with pytest.raises(UnsafeInputError, match=r"nope\.yaml: no such configuration file$"):
        read_yaml(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [1, 2\n")
    with pytest.raises(UnsafeInputError, match=r"^" + str(bad).replace(".", r"\.") + ": not valid YAML"):
        read_yaml(bad)


@pytest.mark.parametrize(
    "text, message",
    [
        ("a: [1, 2\n", "expected ',' or ']', but got '<stream end>' at line 2 column 1"),
        ("a: *nope\n", "found undefined alias 'nope' at line 1 column 4"),
        ("a: 1\n---\nb: 2\n", "but found another document at line 2 column 1"),
        (  # a problem is cut at 80 characters
            "a: !!python/object:os.system x\n",
            "could not determine a constructor for the tag 'tag:yaml.org,2002:python/object:os.system'"[:80]
            + " at line 1 column 4",
        ),
    ],
)
def test_a_yaml_syntax_error_names_the_source_the_problem_and_its_line_and_column_from_one(text, message):
    with pytest.raises(UnsafeInputError) as err:
        parse_yaml(text, "cfg.yaml")
    assert str(err.value) == f"cfg.yaml: not valid YAML ({message})"


def test_yaml_nested_beyond_the_parsers_recursion_is_refused_by_depth_naming_the_source():
    with pytest.raises(UnsafeInputError) as err:
        parse_yaml("[" * 1200 + "]" * 1200, "cfg.yaml")  # the composer recurses 2+ frames a level
    assert str(err.value) == f"cfg.yaml: nested deeper than {safe.MAX_DEPTH} levels"
