"""schemas.fields: the field types the configs and the run record are checked against."""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import pytest

from schemas.fields import check_types, conforms, describe


@pytest.mark.parametrize("annotation,good,bad", [
    ("int", [0, -3, 10 ** 20], ["5", 2.5, float("nan"), True, None]),
    ("float", [0, 1.5, -2], [float("nan"), float("inf"), "1.0", False]),
    ("bool", [True, False], [0, 1, "no", None]),
    ("str", ["", "x"], [1, None, b"x", ["x"]]),
    ("str | None", ["x", None], [0, []]),
    ("dict", [{}, {"a": 1}], ["str", [], None]),
    ("Sequence[str]", [[], ("a",), ["a", "b"]], ["ab", [1], None]),
    ("tuple[str, ...]", [("a", "b"), ["a"]], ["a", [None]]),
    ("tuple[int, int] | None", [(0, 4), [1, 2], None], [[0], [0, 1, 2], ["0", 1], "0/4"]),
    ("list[str] | None", [["a"], None], [["a", 1], "a"]),
])
def test_conforms(annotation, good, bad):
    assert all(conforms(v, annotation) for v in good), annotation
    assert not any(conforms(v, annotation) for v in bad), annotation


def test_describe_and_check_types_name_the_field_and_the_type():
    assert describe("tuple[int, int] | None") == "a list of 2 integers or null"
    assert describe("Sequence[str]") == "a list of strings"

    @dataclasses.dataclass
    class Options:
        workers: int | None = None
        dirs: Sequence[str] = ()
        address: str | None = None

    check_types(Options(workers=2, dirs=["a"]), ValueError)
    with pytest.raises(ValueError, match=r"^--workers must be an integer or null, got 'x'$"):
        check_types(Options(workers="x"), ValueError)
    with pytest.raises(ValueError, match=r"^--dirs must be a list of strings, got 'abc'$"):
        check_types(Options(dirs="abc"), ValueError)
    with pytest.raises(ValueError, match=r"^--ray-address must be a string or null, got 5$"):
        check_types(Options(address=5), ValueError, {"address": "--ray-address"})
    with pytest.raises(ValueError, match=r"got '" + "y" * 79 + r"\.\.\.$"):
        check_types(Options(workers="y" * 500), ValueError)
    with pytest.raises(TypeError, match="cannot check"):
        conforms(1, "set[int]")
