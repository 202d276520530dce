"""The quick paths of an equilibrium's answer give what the general paths give."""

from __future__ import annotations

import json
from typing import Any

import pandas as pd
import pytest

import dispatch
from api.inputs import _object, loads
from api.problems import InputError
from dispatch.model.table import FLOAT_COLUMNS_CELLS, float_columns, table_of_records


def _full(text: str | bytes) -> Any:
    """JSON decoded with every string and key checked (the general hook)."""
    value = json.loads(text, object_pairs_hook=_object)
    assert isinstance(value, dict)
    return value


def _outcome(read: Any, text: str | bytes) -> tuple[str, Any]:
    try:
        return "value", read(text)
    except InputError as exc:
        return "error", exc.items


SEED = json.dumps(dispatch.load_scenario("seed").to_dict())

TEXTS = [
    SEED,
    SEED.encode(),
    '{"name": "x", "name": "y"}',
    '{"market": {"p0": 1, "p0": 2}}',
    '{"name": "a\\ud800b"}',
    '{"na\\udc00me": 1}',
    '{"name": "x", "name": "\\udc00"}',  # a duplicate after a surrogate: the surrogate first
    '{"name": "\\udc00", "name": "x"}',
    '{"name": "x\\\\ud800"}',  # an escaped backslash: no surrogate
    '{"name": "\\u00e9\\u20ac", "k": ["\\ud83d\\ude00"]}',  # a pair is a character
    b'{"name": "a\xed\xa0\x80b"}',  # a raw surrogate, as json reads bytes
    b'{"na\xed\xb0\x80me": 1}',
    b'\xef\xbb\xbf{"name": "x"}',
    '{"name": "x"}'.encode("utf-16"),
    '{"a": [{"b": 1, "b": 2}]}',
]


@pytest.mark.parametrize("text", TEXTS)
def test_loads_refuses_and_keeps_what_the_full_check_does(text: str | bytes) -> None:
    assert _outcome(loads, text) == _outcome(_full, text)


@pytest.mark.parametrize("source", ["seed", "seed-text-demand", "case14", "case118"])
def test_profit_read_first_is_the_accounts_column(source: str) -> None:
    scenario = dispatch.load_scenario(source)
    first = dispatch.equilibrium(scenario)
    profit = first.profit  # before the accounts: computed alone
    assert profit is not None and first.accounts is not None
    pd.testing.assert_series_equal(profit, first.accounts["profit_per_h"], check_exact=True)
    later = dispatch.equilibrium(scenario)
    assert later.accounts is not None  # the accounts first: the profit is their column
    pd.testing.assert_series_equal(later.profit, profit, check_exact=True)


@pytest.mark.parametrize("source", ["seed", "case118"])
def test_a_clean_table_is_the_frame_of_its_columns(source: str) -> None:
    rows = dispatch.load_scenario(source).generators.to_dict("records")
    table = table_of_records(rows)
    names = [r["name"] for r in rows]
    by_column = pd.DataFrame(
        {k: [r[k] for r in rows] for k in rows[0]},
        index=pd.Index(names, dtype=object, name="generator"),
    )
    pd.testing.assert_frame_equal(table, by_column, check_exact=True)
    assert table["xi"].to_numpy().flags["C_CONTIGUOUS"]
    table.loc[names[0], "xi"] = -1.0  # a frame of its own: the records and other tables keep theirs
    assert rows[0]["xi"] != -1.0 and table_of_records(rows)["xi"].iloc[0] == rows[0]["xi"]


def _tables() -> list[pd.DataFrame]:
    seed = dispatch.load_scenario("seed").generators
    mixed = seed.copy()
    mixed.insert(3, "note", "text")  # text inside the span: read column by column
    loose = seed.copy()
    loose["D"] = loose["D"].astype(object)  # numbers as objects
    loose["H"] = loose["H"].astype(int)
    large = pd.concat([seed] * (FLOAT_COLUMNS_CELLS // seed.size + 1))  # read column by column
    return [seed, dispatch.load_scenario("case118").generators, mixed, loose, large]


@pytest.mark.parametrize("table", _tables())
@pytest.mark.parametrize(
    "columns", [["p_min", "p_max", "d"], ["xi", "T_m", "D", "H", "xi"], ["P0"], []]
)
def test_float_columns_are_the_columns_read_one_by_one(
    table: pd.DataFrame, columns: list[str]
) -> None:
    got = float_columns(table, columns)
    assert len(got) == len(columns)
    for k, c in enumerate(columns):
        assert got[k].flags["C_CONTIGUOUS"]
        assert got[k].tobytes() == table[c].to_numpy(dtype=float).tobytes()
    with pytest.raises(KeyError):
        float_columns(table, [*columns, "nonsense"])


def test_float_columns_of_text_fail_as_the_column_does() -> None:
    table = dispatch.load_scenario("seed").generators.copy()
    table["D"] = table["D"].astype(object)
    table.loc["G2", "D"] = "abc"
    with pytest.raises(ValueError, match="abc"):
        table["D"].to_numpy(dtype=float)
    with pytest.raises(ValueError, match="abc"):
        float_columns(table, ["xi", "D"])
    assert float_columns(table, ["xi"])[0].tobytes() == table["xi"].to_numpy(dtype=float).tobytes()
