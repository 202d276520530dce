"""Generator tables: the declared columns, their units and their checks.

Every column of the fixed table format is declared once in :data:`COLUMNS`
with its unit, meaning and valid range, in the manner of PyPSA's component
attribute tables. :func:`read_table` uses the declaration to parse and to
validate; :func:`describe_columns` and :func:`markdown_table` use it to document
(``docs/model.md`` holds the latter's output, checked by ``tests/test_docs.py``).
"""

from __future__ import annotations

import io
import math
import re
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from dispatch.errors import TableError
from dispatch.validation import read_json_file

__all__ = [
    "COLUMNS",
    "NAME_MAX_LENGTH",
    "Column",
    "ExtraColumnsWarning",
    "check_name",
    "describe_columns",
    "float_columns",
    "markdown_table",
    "preview",
    "read_table",
    "strip_comment_lines",
    "table_of_records",
    "validate_table",
]


class ExtraColumnsWarning(UserWarning):
    """A generator table carries columns that ``dispatch`` ignores."""


@dataclass(frozen=True)
class Column:
    """One declared column of the generator table.

    Attributes
    ----------
    name : str
        Column name as it appears in CSV headers and JSON keys.
    unit : str
        Physical unit ("" for dimensionless, "-" for text).
    description : str
        What the value means.
    lower : float
        Lower bound of the valid range.
    lower_strict : bool
        Whether the lower bound itself is excluded.
    optional : bool
        Whether a table may leave the column out (every row then takes
        :attr:`default`); a column that is present must be valid in every row.
    default : str
        For an optional column, what its absence means ("" for a required one).
    """

    name: str
    unit: str
    description: str
    lower: float = -math.inf
    lower_strict: bool = False
    optional: bool = False
    default: str = ""

    @property
    def valid_range(self) -> str:
        """The valid range in interval notation, for messages and documentation."""
        if self.unit == "-":
            return f"non-empty text of at most {NAME_MAX_LENGTH} characters, no control characters"
        if self.lower == -math.inf:
            return "any finite number"
        bracket = "(" if self.lower_strict else "["
        return f"{bracket}{self.lower:g}, inf)"


# The order is the order of the published table and of every export.
COLUMNS: tuple[Column, ...] = (
    Column("name", "-", "unique name of the generating unit"),
    Column("T_m", "s", "turbine time constant", 0.0, True),
    Column("T_e", "s", "governor (valve) time constant", 0.0, True),
    Column("K_m", "", "turbine gain", 0.0, True),
    Column("K_e", "", "governor gain", 0.0),
    Column("D", "pu", "damping constant", 0.0),
    Column("H", "s", "inertia constant", 0.0, True),
    Column("R", "pu", "speed-droop regulation constant", 0.0, True),
    Column("alpha", "$/h", "fixed cost coefficient of c(P) = alpha + beta P + xi P^2"),
    Column("beta", "$/MWh", "linear cost coefficient"),
    Column("xi", "$/MW^2h", "quadratic cost coefficient (convexity needs xi >= 0)", 0.0),
    Column("P0", "MW", "initial electrical output P(0)"),
    Column("d", "MW", "local demand served by the unit"),
    Column("p_min", "MW", "lower output limit"),
    Column("p_max", "MW", "upper output limit"),
    # Optional columns follow the published ones.
    Column(
        "S_n", "MVA", "machine base on which H, D and R are per unit", 0.0, True,
        optional=True, default="the system base (the scenario's plant.s_base_mva)",
    ),
    # Governor limits (dispatch.model.limits): absent, no limit; they need the set-point wrapping.
    Column(
        "v_min_mw", "MW", "valve position lower limit, as the power it admits (K_m X_e)",
        optional=True, default="no limit",
    ),
    Column(
        "v_max_mw", "MW", "valve position upper limit, as the power it admits (K_m X_e)",
        optional=True, default="no limit",
    ),
    Column(
        "ramp_mw_s", "MW/s", "ramp-rate limit of the valve, as the power per second it admits",
        0.0, True, optional=True, default="no limit",
    ),
)  # fmt: skip
#: The required columns, in the order of the published table (docs/model.md, "The generator table").
COLUMN_NAMES: tuple[str, ...] = tuple(c.name for c in COLUMNS if not c.optional)
#: The optional columns: a validated table carries those the input had, after the others.
OPTIONAL_COLUMN_NAMES: tuple[str, ...] = tuple(c.name for c in COLUMNS if c.optional)
ALL_COLUMN_NAMES: tuple[str, ...] = tuple(c.name for c in COLUMNS)
NUMERIC_COLUMNS: tuple[Column, ...] = tuple(c for c in COLUMNS if c.unit != "-")


#: Longest name of a unit (or agent), in characters.
NAME_MAX_LENGTH = 100
#: Characters no name may hold: the C0 and C1 control characters (NUL, tab, newline, …).
_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f]")
#: The code points str.strip removes: Unicode's white space (tests check the list).
_BLANKS = np.array([0x09, 0x0A, 0x0B, 0x0C, 0x0D, 0x1C, 0x1D, 0x1E, 0x1F, 0x20, 0x85, 0xA0, 0x1680,
                    *range(0x2000, 0x200B), 0x2028, 0x2029, 0x202F, 0x205F, 0x3000])  # fmt: skip
#: Characters of a value echoed in a message, at most.
PREVIEW_LENGTH = 40


def preview(value: object, limit: int = PREVIEW_LENGTH) -> str:
    """A value as messages show it: its ``repr``, cut to ``limit`` characters.

    Parameters
    ----------
    value : object
        What a message quotes (a name, a value).
    limit : int
        Longest text shown, in characters.

    Examples
    --------
    >>> preview("G1")
    "'G1'"
    >>> preview("x" * 100_000, limit=8)
    "'xxxxxxxx'… (100000 characters)"
    """
    text = value if isinstance(value, str) else str(value)
    if len(text) <= limit:
        return repr(text)
    return f"{text[:limit]!r}… ({len(text)} characters)"


def check_name(value: object, *, row: int) -> str:
    """The rule for the name of a unit (or agent), in every input path.

    A name is text (numbers read from CSV count as their text), stripped of
    surrounding blanks, not empty, at most :data:`NAME_MAX_LENGTH` characters,
    with no control character (NUL, tab, newline, …). ``#`` is an ordinary
    character in a name: only a line that *starts* with ``#`` is a comment in a
    CSV table. Messages show at most :data:`PREVIEW_LENGTH` characters of it.

    Parameters
    ----------
    value : object
        The raw name.
    row : int
        Its 1-based row, named in the error (the name itself may be the problem).

    Returns
    -------
    str
        The stripped name.

    Raises
    ------
    TableError
        Naming ``row <row>`` and the field ``name``.

    Examples
    --------
    >>> check_name("  G#1 ", row=1)
    'G#1'
    >>> check_name("G\\x001", row=3)
    Traceback (most recent call last):
    ...
    dispatch.errors.TableError: generator 'row 3', field 'name': the name 'G\\x001' contains a control character (U+0000); names are printable text
    """
    where = f"row {row}"
    if value is None or (isinstance(value, float) and math.isnan(value)):
        raise TableError("the name is missing", field="name", generator=where)
    text = (value if isinstance(value, str) else str(value)).strip()
    if not text:
        raise TableError("the name is empty", field="name", generator=where)
    bad = _CONTROL.search(text)
    if bad is not None:
        raise TableError(
            f"the name {preview(text)} contains a control character "
            f"(U+{ord(bad.group()):04X}); names are printable text",
            field="name",
            generator=where,
        )
    if len(text) > NAME_MAX_LENGTH:
        raise TableError(
            f"the name {preview(text)} is longer than {NAME_MAX_LENGTH} characters",
            field="name",
            generator=where,
        )
    return text


def strip_comment_lines(text: str) -> str:
    """CSV text with its comment lines (first non-blank character ``#``) blanked.

    The lines stay (empty), so that a parser's line numbers still count the
    lines of the file; a ``#`` anywhere else is data.

    Parameters
    ----------
    text : str
        The CSV text.

    Examples
    --------
    >>> strip_comment_lines("# note\\nname\\nG#1\\n  # indented note").split("\\n")
    ['', 'name', 'G#1', '']
    """
    return "\n".join("" if line.lstrip().startswith("#") else line for line in text.split("\n"))


def describe_columns() -> pd.DataFrame:
    """The table format as a DataFrame: column, unit, meaning, valid range, default.

    Examples
    --------
    >>> from dispatch.model.table import describe_columns
    >>> describe_columns().loc["T_m", "unit"]
    's'
    >>> doc = describe_columns()
    >>> bool(doc.loc["S_n", "required"]), doc.loc["S_n", "default"]
    (False, "the system base (the scenario's plant.s_base_mva)")
    """
    return pd.DataFrame(
        {
            "unit": [c.unit for c in COLUMNS],
            "description": [c.description for c in COLUMNS],
            "valid range": [c.valid_range for c in COLUMNS],
            "required": [not c.optional for c in COLUMNS],
            "default": [c.default for c in COLUMNS],
        },
        index=pd.Index(ALL_COLUMN_NAMES, name="column"),
    )


def markdown_table() -> str:
    """The table format as a Markdown table, as ``docs/model.md`` shows it.

    One row per column of :data:`COLUMNS`, in their order: name, unit ("–" for a
    dimensionless or text column), meaning and valid range; an optional column
    says so and what its absence means.

    Returns
    -------
    str
        The Markdown lines, header first, ending with a newline.

    Examples
    --------
    >>> lines = markdown_table().splitlines()
    >>> lines[0]
    '| column | unit | meaning | valid range |'
    >>> lines[3]
    '| `T_m` | s | turbine time constant | (0, inf) |'
    """
    lines = ["| column | unit | meaning | valid range |", "|---|---|---|---|"]
    for c in COLUMNS:
        name = f"`{c.name}`" + (" (optional)" if c.optional else "")
        valid = c.valid_range + (f"; absent: {c.default}" if c.optional else "")
        cells = (name, c.unit if c.unit not in ("", "-") else "–", c.description, valid)
        lines.append("| " + " | ".join(x.replace("|", "\\|") for x in cells) + " |")
    return "\n".join(lines) + "\n"


def _row_label(names: pd.Series, pos: int) -> str:
    name = names.iloc[pos]
    if isinstance(name, str) and name.strip():
        return name
    return f"row {pos + 1}"


def _clean_names(raw: pd.Series) -> np.ndarray | None:
    """The names (an object array) when every one passes :func:`check_name` unchanged, else None.

    The names are joined, NUL-separated, into one text read as an array of code
    points: the lengths, the control characters and the blanks at either end of
    each name are then array operations, a few milliseconds for a million names
    where pandas' string methods make Python calls per name. Names that need
    stripping, or that are not ``str``, go to the row loop, which applies the
    rule one by one and words the error.
    """
    names = raw.tolist()
    n = len(names)
    if set(map(type, names)) != {str}:
        return None
    joined = "\x00".join(names)
    # ASCII text (flagged by CPython, so the test is free) encodes by a copy.
    if joined.isascii():
        codes: np.ndarray = np.frombuffer(joined.encode("ascii"), np.uint8)
    else:
        # "surrogatepass": a lone surrogate is one code point, as len() counts it.
        codes = np.frombuffer(joined.encode("utf-32-le", "surrogatepass"), np.uint32)
    control = (codes < 0x20) | ((codes >= 0x7F) & (codes <= 0x9F))
    # NUL is a control character, so no valid name holds the separator: the only
    # control characters must be the n - 1 separators.
    separators = np.flatnonzero(codes == 0)
    if len(separators) != n - 1 or np.count_nonzero(control) != n - 1:
        return None
    starts = np.concatenate(([0], separators + 1))
    ends = np.concatenate((separators, [len(codes)]))
    lengths = ends - starts
    if lengths.min() == 0 or lengths.max() > NAME_MAX_LENGTH:
        return None
    if np.isin(codes[starts], _BLANKS).any() or np.isin(codes[ends - 1], _BLANKS).any():
        return None
    if len(set(names)) != n:
        return None
    # A copy of the column's object array: no per-name work, unlike a list → array.
    return raw.to_numpy(dtype=object, copy=True)


def validate_table(frame: pd.DataFrame) -> pd.DataFrame:
    """Check a generator table against :data:`COLUMNS` and return a clean copy.

    The result has the required columns in their declared order, then the
    optional ones (``S_n``) that ``frame`` has, ``name`` as text and every other
    column as ``float64``; its index is the generator names.

    Parameters
    ----------
    frame : pandas.DataFrame
        One row per unit with at least the required columns. An optional column,
        when present, is checked like the others; columns that are not declared
        are dropped with an :class:`ExtraColumnsWarning`.

    Returns
    -------
    pandas.DataFrame

    Raises
    ------
    TableError
        A missing column, a missing, non-numeric or non-finite value, a value
        outside its valid range, ``p_min > p_max``, or a duplicate or empty
        name. The message names the generator (or row) and the column.

    Examples
    --------
    >>> import dispatch
    >>> table = dispatch.load_scenario().generators
    >>> validate_table(table.reset_index(drop=True)).index[0]
    'G1'
    """
    if not isinstance(frame, pd.DataFrame):
        raise TableError("a generator table must be a pandas DataFrame", field="generators")
    if "name" in frame.columns:
        # Positions only: a new axis on the same columns, not a copy of the table (a
        # shallow copy shares the data; set_axis(copy=False) is deprecated in pandas 3).
        frame = frame.copy(deep=False)
        frame.index = pd.RangeIndex(len(frame))
    else:
        frame = frame.reset_index()
    if len(frame) == 0:
        raise TableError("the generator table has no rows", field="generators")
    missing = [c for c in COLUMN_NAMES if c not in frame.columns]
    if missing:
        raise TableError(
            f"missing column(s) {', '.join(missing)}; a generator table needs "
            f"{', '.join(COLUMN_NAMES)}",
            field=missing[0],
        )
    extra = [str(c) for c in frame.columns if c not in ALL_COLUMN_NAMES]
    if extra:
        warnings.warn(
            f"ignoring column(s) not in the generator table format: {', '.join(extra)}",
            ExtraColumnsWarning,
            stacklevel=2,
        )

    raw_names = frame["name"]
    names: list[str] = []
    seen: dict[str, int] = {}
    # Fast check of the names (check_name's rule) on names that are already clean
    # text, then on their text stripped (numbers, padded text: check_name's result
    # when no name is missing); the row loop below runs only for the others, and
    # to word an error.
    fast = _clean_names(raw_names)
    if fast is None and not raw_names.isna().any():
        fast = _clean_names(raw_names.astype(str).str.strip())
    if fast is not None:
        raw_names = raw_names.iloc[:0]
    for pos, value in enumerate(raw_names):
        text = check_name(value, row=pos + 1)
        if text in seen:
            raise TableError(
                f"duplicate name (also row {seen[text] + 1}); names must be unique",
                field="name",
                generator=text,
            )
        seen[text] = pos
        names.append(text)
    name_array = fast if fast is not None else np.array(names, dtype=object)
    name_series = pd.Series(name_array, copy=False)

    present = [c for c in NUMERIC_COLUMNS if not (c.optional and c.name not in frame.columns)]
    block = _valid_block(frame, present)
    clean: dict[str, np.ndarray] = {}
    for col in present if block is None else ():  # a doubt: column by column, to word it
        values = frame[col.name]
        numeric = pd.to_numeric(values, errors="coerce")
        out = numeric.to_numpy(dtype=float, na_value=np.nan)
        # Only the flagged entries are looked at one by one, for the message.
        flagged = np.isnan(out)
        if values.dtype == object:
            flagged |= np.fromiter((isinstance(v, bool) for v in values), bool, len(values))
        for pos in np.flatnonzero(flagged)[:1]:
            original = values.iloc[pos]
            if original is None or (isinstance(original, float) and math.isnan(original)):
                reason = "the value is missing"
            elif pd.isna(original) or (isinstance(original, str) and not original.strip()):
                reason = "the value is missing"
            else:
                reason = f"{original!r} is not a number"
            raise TableError(reason, field=col.name, generator=_row_label(name_series, int(pos)))
        bad = ~np.isfinite(out)
        if bad.any():
            pos = int(np.flatnonzero(bad)[0])
            raise TableError(
                f"{out[pos]:g} is not finite",
                field=col.name,
                generator=_row_label(name_series, pos),
            )
        if col.lower > -math.inf:
            low = out <= col.lower if col.lower_strict else out < col.lower
            if low.any():
                pos = int(np.flatnonzero(low)[0])
                relation = "> " if col.lower_strict else ">= "
                raise TableError(
                    f"{out[pos]:g}{' ' + col.unit if col.unit else ''} is out of range: it must be"
                    f" {relation}{col.lower:g} ({col.description})",
                    field=col.name,
                    generator=_row_label(name_series, pos),
                )
        clean[col.name] = out
    if block is None:
        block = np.column_stack([clean[c.name] for c in present])
    at = {c.name: j for j, c in enumerate(present)}
    p_min, p_max = block[:, at["p_min"]], block[:, at["p_max"]]
    inverted = p_min > p_max
    if inverted.any():
        pos = int(np.flatnonzero(inverted)[0])
        raise TableError(
            f"p_min = {p_min[pos]:g} MW exceeds p_max = {p_max[pos]:g} MW",
            field="p_min",
            generator=str(name_array[pos]),
        )
    return _clean_frame(name_array, present, block)


def _clean_frame(names: np.ndarray, present: list[Column], block: np.ndarray) -> pd.DataFrame:
    """The clean table of checked names (an object array) and values (one column per
    ``present`` column)."""
    columns: dict[str, np.ndarray] = {"name": names}
    columns.update((c.name, block[:, j]) for j, c in enumerate(present))
    return pd.DataFrame(columns, index=pd.Index(names, name="generator", copy=False))


_KNOWN = frozenset(ALL_COLUMN_NAMES)
#: Records beyond this many go to the table check as a DataFrame (its name check is
#: array operations; the loop of :func:`_clean_records` is per name).
_RECORDS_LOOP_MAX = 1000
#: Tables of at most this many cells go to :func:`float_columns` as one array of objects
#: (boxing each cell costs less than a Series per column up to about this size).
FLOAT_COLUMNS_CELLS = 4096


def _clean_records(records: list[Mapping[str, Any]]) -> pd.DataFrame | None:
    """The clean table of ``records`` when each one is clean as it stands, else None.

    Clean: every record has the same keys, all of them columns of the table and the
    required ones among them; each name passes :func:`check_name` unchanged and
    names are unique; each value is a ``float``, finite and in its column's range;
    ``p_min <= p_max``. That is the table check on the records' values themselves,
    without pandas' conversion of each column of a frame (most of a small table's
    check). Any doubt (extra keys, a key missing from a record, an ``int``, text,
    a bad value) gives None: :func:`validate_table` decides, and words the error.
    """
    n = len(records)
    if n == 0 or n > _RECORDS_LOOP_MAX:
        return None
    keys = records[0].keys()
    if not _KNOWN.issuperset(keys) or any(c not in keys for c in COLUMN_NAMES):
        return None
    present = [c for c in NUMERIC_COLUMNS if c.name in keys]
    wanted = [c.name for c in present]
    names: list[Any] = []
    values: list[list[Any]] = []
    for record in records:
        if record.keys() != keys:
            return None
        names.append(record["name"])
        values.append([record[c] for c in wanted])
    if any(type(v) is not float for row in values for v in row):
        return None  # ints, bools, text, None: the frame's dtypes decide
    for pos, name in enumerate(names):
        if type(name) is not str:
            return None
        try:
            if check_name(name, row=pos + 1) != name:
                return None
        except TableError:
            return None
    if len(set(names)) != n:
        return None
    block = np.array(values, dtype=float).reshape(n, len(present))
    if not _in_range(block, present):
        return None
    at = {c.name: j for j, c in enumerate(present)}
    if (block[:, at["p_min"]] > block[:, at["p_max"]]).any():
        return None
    return _clean_frame(np.array(names, dtype=object), present, block)


def table_of_records(records: Iterable[Mapping[str, Any]]) -> pd.DataFrame:
    """The checked table of generator records: ``validate_table`` of the records' frame.

    Records that are clean as they stand (as a validated JSON body gives them: the
    table's keys, ``float`` values) are checked and assembled without a DataFrame in
    between; the others go through :func:`validate_table`, which gives the same table
    or the same error.

    Parameters
    ----------
    records : iterable of dict
        One dict per unit with the keys of :data:`COLUMNS`.

    Returns
    -------
    pandas.DataFrame
        As :func:`validate_table` returns it.

    Raises
    ------
    TableError
        As :func:`validate_table` raises it.

    Examples
    --------
    >>> row = {"name": "G1", "T_m": 0.35, "T_e": 0.1, "K_m": 1.0, "K_e": 1.0, "D": 5.0,
    ...        "H": 4.0, "R": 0.05, "alpha": 5.0, "beta": 12.0, "xi": 1.0, "P0": 30.0,
    ...        "d": 30.0, "p_min": 20.0, "p_max": 30.0}
    >>> table_of_records([row]).loc["G1", "p_max"]
    np.float64(30.0)
    >>> table_of_records([{**row, "p_min": 40.0}])
    Traceback (most recent call last):
    ...
    dispatch.errors.TableError: generator 'G1', field 'p_min': p_min = 40 MW exceeds p_max = 30 MW
    """
    rows = list(records)
    if not all(isinstance(r, Mapping) for r in rows):
        raise TableError("JSON generator records must be a list of objects", field="generators")
    clean = _clean_records(rows)
    if clean is not None:
        return clean
    return validate_table(pd.DataFrame.from_records(rows))


def float_columns(table: pd.DataFrame, columns: Sequence[str]) -> list[np.ndarray]:
    """Columns of a table as float arrays: ``table[c].to_numpy(dtype=float)`` of each ``c``,
    at the cost of about one read of a small table.

    Each first read of a frame's column builds a Series, most of the work of reading
    a small table; a table of at most :data:`FLOAT_COLUMNS_CELLS` cells is read as one
    array of objects instead and its columns converted, a larger one (or one whose
    values do not convert) column by column.

    Parameters
    ----------
    table : pandas.DataFrame
        A table holding ``columns``.
    columns : sequence of str
        The columns wanted.

    Returns
    -------
    list of numpy.ndarray
        One contiguous array per column, of ``len(table)`` values; a large table's may
        share memory with it (as ``to_numpy`` does): read them, do not write to them.

    Raises
    ------
    KeyError
        A column the table lacks.

    Examples
    --------
    >>> import dispatch
    >>> p_min, p_max = float_columns(dispatch.load_scenario().generators, ["p_min", "p_max"])
    >>> float(p_min[0]), float(p_max[0])
    (20.0, 30.0)
    """
    rows, width = table.shape
    if rows * width <= FLOAT_COLUMNS_CELLS:
        # the labels as one list: iterating an Index boxes each label at a cost per label
        at = dict(zip(table.columns.tolist(), range(width), strict=True))
        picks = [at.get(c, -1) for c in columns]
        if len(at) == width and -1 not in picks:
            try:
                return list(table.to_numpy()[:, picks].T.astype(float, order="C"))
            except (TypeError, ValueError):  # a value that is no number: as each column says
                pass
    return [table[c].to_numpy(dtype=float) for c in columns]


def _valid_block(frame: pd.DataFrame, columns: list[Column]) -> np.ndarray | None:
    """The numeric columns as one (N, k) float array when every value is a finite number
    in its range, else None.

    A handful of array operations for the whole table, where the column loop of
    :func:`validate_table` costs a few pandas calls per column; any doubt (a column
    that is not of a number dtype, a missing or bad value) is left to that loop,
    which finds the first bad value and words the error.
    """
    kinds = dict(zip(frame.columns, (dtype.kind for dtype in frame.dtypes), strict=True))
    names = [c.name for c in columns]
    if len(kinds) != len(frame.columns) or any(kinds[n] not in "fiu" for n in names):
        return None  # text, booleans, objects or duplicate column names
    # column by column: a take of the frame's columns costs more than the copies
    block = np.column_stack([frame[n].to_numpy(dtype=float, na_value=np.nan) for n in names])
    return block if _in_range(block, columns) else None


def _in_range(block: np.ndarray, columns: list[Column]) -> bool:
    """Whether every value of the (N, k) block is finite and above its column's bound."""
    lower = np.array([c.lower for c in columns])
    strict = np.array([c.lower_strict for c in columns])
    with np.errstate(invalid="ignore"):
        low = np.where(strict, block <= lower, block < lower)
    return bool(np.isfinite(block).all() and not low.any())


def _read_csv_text(text: str, origin: str) -> pd.DataFrame:
    nul = text.find("\x00")
    if nul >= 0:
        # pandas' parser would silently cut the cell there ("G\x001" -> "G").
        line = text.count("\n", 0, nul) + 1
        raise TableError(
            f"the CSV table contains a NUL character (line {line}); names are printable text",
            field=origin,
        )
    text = strip_comment_lines(text)
    try:
        frame = pd.read_csv(io.StringIO(text), skipinitialspace=True, dtype={"name": str})
    except pd.errors.ParserError as exc:
        # pandas says "Expected 15 fields in line 4, saw 16": keep its line number.
        raise TableError(f"cannot parse CSV: {exc}".strip(), field=origin) from exc
    except pd.errors.EmptyDataError as exc:
        raise TableError("the CSV table is empty", field=origin) from exc
    except UnicodeDecodeError as exc:
        raise TableError("the CSV table is not UTF-8 text", field=origin) from exc
    if not isinstance(frame.index, pd.RangeIndex):
        # The first data row has more fields than the header: pandas would silently take
        # the first column(s) as the index and shift every value one column left.
        lines = (k for k, line in enumerate(text.splitlines(), 1) if line.strip())
        next(lines)  # the header
        fields = len(frame.columns) + frame.index.nlevels
        raise TableError(
            f"cannot parse CSV: Expected {len(frame.columns)} fields in line {next(lines)}, "
            f"saw {fields}",
            field=origin,
        )
    return frame


def _records_frame(records: Any, origin: str) -> pd.DataFrame:
    if isinstance(records, Mapping) and "generators" in records:
        records = records["generators"]
    if not isinstance(records, list) or not all(isinstance(r, Mapping) for r in records):
        raise TableError("JSON generator records must be a list of objects", field=origin)
    return pd.DataFrame.from_records(list(records))


def read_table(
    source: str | Path | pd.DataFrame | Iterable[Mapping[str, Any]] | Mapping[str, Any] | bytes,
) -> pd.DataFrame:
    """Read and validate a generator table.

    Parameters
    ----------
    source : path, CSV text or bytes, pandas.DataFrame, list of dict or dict
        A ``.csv`` or ``.json`` file (JSON: a list of records, or an object
        with a ``"generators"`` list), CSV content, a DataFrame, records
        with the keys of :data:`COLUMNS`, or an object with a ``"generators"`` list.

    Returns
    -------
    pandas.DataFrame
        The validated table (see :func:`validate_table`).

    Raises
    ------
    TableError
        Unreadable input (the message gives the parser's line) or a bad value.

    Examples
    --------
    >>> from dispatch.model.table import read_table
    >>> csv = "name,T_m,T_e,K_m,K_e,D,H,R,alpha,beta,xi,P0,d,p_min,p_max\\n"
    >>> csv += "G1,0.35,0.1,1,1,5,4,0.05,5,12,1,30,30,20,30\\n"
    >>> read_table(csv.encode()).loc["G1", "p_max"]
    np.float64(30.0)
    """
    if isinstance(source, pd.DataFrame):
        return validate_table(source)
    if isinstance(source, bytes):
        try:
            text = source.decode("utf-8-sig")
        except UnicodeDecodeError as exc:
            raise TableError("the CSV table is not UTF-8 text", field="table") from exc
        return validate_table(_read_csv_text(text, "table"))
    if isinstance(source, str) and "\n" in source:
        return validate_table(_read_csv_text(source, "table"))
    if isinstance(source, (str, Path)):
        path = Path(source)
        if not path.is_file():
            raise TableError(f"no such file: {path}", field="table")
        if path.suffix.lower() == ".json":
            return validate_table(_records_frame(read_json_file(path, TableError), str(path)))
        return validate_table(_read_csv_text(path.read_text(encoding="utf-8-sig"), str(path)))
    if isinstance(source, Mapping):  # a JSON body {"generators": [...]}
        return validate_table(_records_frame(source, "generators"))
    if isinstance(source, Iterable):
        return validate_table(_records_frame(list(source), "generators"))
    raise TableError(f"cannot read a generator table from {type(source).__name__}", field="table")
