"""Tests of piezo_hil.formatting: the number, table and strict-JSON helpers the tools share."""

from __future__ import annotations

import json
import math

import numpy as np

from piezo_hil.formatting import format_number, json_ready, text_table


def test_format_number_cells():
    assert format_number(None) == "-"
    assert format_number(True) == "on" and format_number(False) == "off"
    assert format_number(1.23456) == "1.23" and format_number(7, "g") == "7"
    assert [format_number(v) for v in (math.inf, -math.inf, math.nan)] == ["inf", "-inf", "nan"]
    assert format_number(math.nan, ".1f", nonfinite="-") == "-"
    assert format_number("zvd") == "zvd"


def test_text_table_aligns_numbers_right_and_strips_trailing_blanks():
    table = text_table(["#", "name", "value"], [["1", "a", "2.50"], ["10", "long name", "-1"]])
    assert table.split("\n") == [
        "#   name       value",
        "--  ---------  -----",
        "1           a   2.50",
        "10  long name     -1",
    ]
    left = text_table(["k", "v"], [["alpha", "1"]], right_align=False)
    assert left.split("\n") == ["k      v", "-----  -", "alpha  1"]
    assert text_table(["a", "bb"], []).split("\n") == ["a  bb", "-  --"]


def test_json_ready_gives_strict_json():
    obj = {"x": np.float32(1.5), "nan": math.nan, "arr": np.array([1.0, np.inf]), "t": (np.int64(3), -math.inf),
           "_private": 1, "nested": {"_k": math.nan}}
    out = json_ready(obj)
    assert out == {"x": 1.5, "nan": None, "arr": [1.0, None], "t": [3, None], "_private": 1, "nested": {"_k": None}}
    json.dumps(out, allow_nan=False)
    assert json_ready(obj, drop_private=True) == {"x": 1.5, "nan": None, "arr": [1.0, None], "t": [3, None],
                                                  "nested": {}}
