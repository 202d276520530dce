"""Standard grid cases in: MATPOWER files, PYPOWER case dicts, pandapower networks.

:func:`read_case` turns a case into a :class:`GridCase`: a generator table in the
fixed format (plus the machine base ``S_n`` and the ``bus``), the buses with their
demand, the branches, a market, and two logs: :attr:`GridCase.notes` (every unit
or bus that needed a decision) and :attr:`GridCase.defaults_used` (every value
that the case did not give).

Sources
-------
- a shipped name, ``"case14"``, ``"case30"``, ``"case39"``, ``"case57"``,
  ``"case118"`` or ``"case300"`` (``data/cases/``: PYPOWER's copies of the
  MATPOWER cases), or a PGLib-OPF case by its file stem (``"pglib_opf_case5_pjm"``
  …: CC BY 4.0); provenance of both in ``data/cases/README.md``;
- a path to a MATPOWER ``.m`` file (parsed by ``matpowercaseframes``);
- a PYPOWER case dict (``baseMVA``, ``bus``, ``gen``, ``branch``, ``gencost``);
- a pandapower network (converted by pandapower's own ``to_mpc``; needs the
  ``grid`` extra, ``pip install "dispatch[grid]"``), or the dict that
  ``to_mpc(net)["mpc"]`` gives (known by its ``bus_dc`` and ``branch_dc``
  matrices). pandapower's converter widens every P limit by its OPF tolerance
  (1e-10 MW), which is undone with a note, so that a lower limit of 0 is not
  read as storage; its notes also say which unit is the external grid and how
  much non-controllable static generation it netted off the bus demand.

Mapping
-------
Generators
    Only in-service units (``GEN_STATUS > 0``, not at an isolated bus) become
    rows. ``p_min, p_max = PMIN, PMAX``; ``P0`` is ``PG`` clipped into
    ``[p_min, p_max]``; ``S_n`` is ``mBase`` (MVA) where that is a rating the
    unit can have (``mBase >= max(|PMIN|, |PMAX|)``), else
    ``max(|PMIN|, |PMAX|) / 0.9`` (a rated power factor of 0.9; MATPOWER's
    cases mostly carry ``mBase = baseMVA`` as a placeholder), else ``baseMVA``
    for a unit of no capacity. Names are ``G<k>@bus<b>``: k the unit's row in
    the case's gen matrix (1-based, out-of-service rows counted, so names do
    not shift when a unit is switched off), b its bus number.
Costs
    Polynomial ``gencost`` rows ``c2, c1, c0`` give ``xi, beta, alpha``
    (degree 1 or 0: ``xi = 0``, and ``beta = 0`` for degree 0; higher degrees
    with zero leading coefficients are read as quadratic; a true cubic or a
    concave quadratic is a :class:`CaseError`). Piecewise-linear costs are a
    :class:`CaseError` by default; ``piecewise="fit"`` replaces each by the
    convex quadratic closest to its breakpoints in least squares (``xi >= 0``),
    with a note giving the largest deviation. Start-up and shut-down costs do
    not enter a dispatch and are ignored (with a note).
Special units
    ``p_min = p_max`` (a fixed output, or no capacity at 0), ``p_max = 0 >
    p_min`` (a dispatchable load), ``p_min < 0 < p_max`` (storage, pumping),
    zero or linear costs: each is kept and reported in the notes. A unit
    without cost curvature (``2·xi + a = 0``) is a step in the equilibrium,
    which the exact solver handles; the distributed rule needs
    ``2·xi + a > 0`` for it to converge, so the note says so. No cost is
    invented.
Demand
    Each bus's demand is ``PD + GS`` (the shunt conductance's MW at 1 pu
    voltage, which MATPOWER's DC model counts as load; isolated buses are left
    out). It goes to the electrically nearest in-service generator: shortest
    path over the in-service branches weighted by ``|x|`` (parallel branches
    combined as parallel reactances), by ``scipy.sparse.csgraph.dijkstra``.
    Ties (within 1e-9 relative) are split evenly among the tied generators,
    so ``Σ d_i = Σ (PD + GS)``. A bus that carries demand but reaches no
    in-service generator is a :class:`CaseError`.
Branches
    From and to bus, reactance ``x`` (pu on ``baseMVA``), ``RATE_A`` as
    ``rate_a_mva`` (0 in MATPOWER means unlimited: ``inf`` here), status; the
    DC grid with its ratings: :meth:`dispatch.market.lines.Transmission.from_case`.
Dynamics
    Not in MATPOWER: textbook defaults on the machine base ``S_n``, overridden
    by a dynamic-data table (see :mod:`dispatch.io.dynamics`).

Market defaults
---------------
A case is price-taking: ``a = 0`` and ``p0 = λ``, the system marginal price of
the least-cost dispatch at the case's demand (the DC OPF without line limits).
Then the equilibrium is that least-cost dispatch, ``μ* = 0`` and the price
``p(σ*) = p0 = λ`` is the marginal cost of every unit not at a limit: never
negative when the costs are not. :attr:`GridCase.market` is ``{"p0": λ, "a": 0.0}``.

Why one module: the sources, the mapping and the outside check (PYPOWER's DC OPF)
share the parsed matrices and one log of notes; each step of the mapping reads
what the one before decided, and a reader follows a unit from its gen row to its
table row in one file.

Examples
--------
>>> case = read_case("case14")
>>> case.generators.shape[0], round(case.total_demand_mw, 1), round(case.market["p0"], 4)
(5, 259.0, 39.0162)
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matpowercaseframes import CaseFrames
from pypower import idx_brch, idx_bus, idx_cost, idx_gen
from scipy import optimize, sparse
from scipy.sparse.csgraph import dijkstra

from dispatch.errors import CaseError
from dispatch.io.data import data_path
from dispatch.io.dynamics import apply_dynamics
from dispatch.io.matpower import rundcopf_with_limits
from dispatch.market.cournot import market_from_table
from dispatch.market.equilibrium import solve_dispatch
from dispatch.model.table import COLUMN_NAMES, validate_table

__all__ = [
    "GRID_COLUMNS",
    "CaseError",
    "GridCase",
    "dc_opf_dispatch",
    "grid_case_names",
    "least_cost_price",
    "read_case",
]

RATED_POWER_FACTOR = 0.9
_TIE_RTOL = 1e-9
# Matrices that pandapower's to_ppc/to_mpc add and MATPOWER's and PYPOWER's cases lack; its
# converter then widened every P limit by its default OPF tolerance (_add_ppc_options' delta).
_PANDAPOWER_KEYS = frozenset({"bus_dc", "branch_dc"})
_PANDAPOWER_DELTA = 1e-10
_DIJKSTRA_BLOCK = 256  # sources per shortest-path block
_REQUIRED = {"bus": idx_bus.GS + 1, "gen": idx_gen.PMIN + 1, "branch": idx_brch.BR_STATUS + 1,
             "gencost": idx_cost.COST}  # fmt: skip
_CURVATURE = (
    "kept: the equilibrium treats the unit exactly as a step; the distributed rule "
    "needs 2·xi + a > 0 for it to converge (a = 0 by default); no cost invented"
)


#: The columns of :attr:`GridCase.generators`: the fixed table, then S_n and bus.
GRID_COLUMNS: tuple[str, ...] = (*COLUMN_NAMES, "S_n", "bus")


@dataclass(frozen=True)
class GridCase:
    """A grid case read into the package's terms.

    Attributes
    ----------
    name : str
    base_mva : float
        The case's system base ``baseMVA``.
    generators : pandas.DataFrame
        One row per in-service unit, indexed by name, with the fixed table
        columns, ``S_n`` (machine base, MVA) and ``bus``. ``H``, ``D`` and ``R``
        are per unit on ``S_n``.
    buses : pandas.DataFrame
        Indexed by bus number: ``type``, ``pd_mw``, ``gs_mw``, ``demand_mw``
        (``PD + GS``, 0 at isolated buses) and ``served_by`` (names, comma-separated).
    branches : pandas.DataFrame
        ``from_bus``, ``to_bus``, ``x_pu``, ``rate_a_mva`` (inf: unlimited), ``in_service``.
    market : dict
        ``{"p0": λ, "a": 0.0}`` in $/MWh and $/MWh per MW.
    notes : pandas.DataFrame
        ``unit`` (a generator name, ``bus N``, ``branch k`` or ``""`` for the
        case), ``what`` and ``action``.
    defaults_used : pandas.DataFrame
        ``unit``, ``column``, ``value`` and ``source`` of every default used.
    matpower : dict
        The case as parsed (``baseMVA``, ``bus``, ``gen``, ``branch``, ``gencost``).
    source : str
        Where the case came from.
    """

    name: str
    base_mva: float
    generators: pd.DataFrame
    buses: pd.DataFrame
    branches: pd.DataFrame
    market: dict[str, float]
    notes: pd.DataFrame
    defaults_used: pd.DataFrame
    matpower: dict[str, Any] = field(repr=False)
    source: str = ""

    @property
    def table(self) -> pd.DataFrame:
        """The generator table in the fixed format (without ``S_n`` and ``bus``)."""
        return self.generators[list(COLUMN_NAMES)]

    @property
    def n_buses(self) -> int:
        return int(self.buses.shape[0])

    @property
    def n_units(self) -> int:
        return int(self.generators.shape[0])

    @property
    def total_demand_mw(self) -> float:
        return float(math.fsum(self.generators["d"]))

    @property
    def description(self) -> str:
        return (
            f"{self.name}: {self.n_units} in-service units on {self.n_buses} buses, demand "
            f"{self.total_demand_mw:.2f} MW; price-taking market at the least-cost marginal "
            f"price {self.market['p0']:.4f} $/MWh; dynamics from textbook defaults where "
            "none were given"
        )

    def to_body(self) -> dict[str, Any]:
        """A scenario body (the HTTP format) with this case's table and market.

        Examples
        --------
        >>> body = read_case("case14").to_body()
        >>> len(body["generators"]), body["market"]["a"]
        (5, 0.0)
        """
        return {
            "name": self.name,
            "description": self.description,
            "generators": [
                {k: (v if k == "name" else float(v)) for k, v in row.items()}
                for row in self.table.to_dict(orient="records")
            ],
            "market": dict(self.market),
        }


def grid_case_names() -> list[str]:
    """The shipped grid cases, smallest first.

    Examples
    --------
    >>> len(grid_case_names()), grid_case_names()[:3]
    (11, ['pglib_opf_case5_pjm', 'case14', 'case30'])
    """
    names = [p.stem for p in data_path("cases").glob("*.m")]
    return sorted(names, key=lambda n: (int(re.sub(r"\D", "", n) or 0), n))


def read_case(
    source: Any,
    dynamics: Any = None,
    *,
    name: str | None = None,
    piecewise: str = "error",
) -> GridCase:
    """Read a grid case.

    Parameters
    ----------
    source : str, path, dict or pandapowerNet
        A shipped name (:func:`grid_case_names`), a MATPOWER ``.m`` file, a
        PYPOWER case dict, or a pandapower network.
    dynamics : DataFrame, path or records, optional
        Dynamic data merged by generator ``name`` or ``bus``
        (:mod:`dispatch.io.dynamics`); defaults fill the rest.
    name : str, optional
        The case's name (default: the shipped name, the ``.m`` file's function
        name, the network's name, or ``"case"``).
    piecewise : {"error", "fit"}
        What to do with piecewise-linear costs: refuse them, or replace each by
        its least-squares convex quadratic.

    Returns
    -------
    GridCase

    Raises
    ------
    CaseError
        An unknown name, a missing or malformed matrix, no in-service
        generator, ``PMAX < PMIN``, an unsupported cost, a load that no
        generator reaches, or pandapower missing for a network.
    InfeasibleError
        The demand lies outside ``[Σ p_min, Σ p_max]``.

    Examples
    --------
    >>> case = read_case("case30")
    >>> g = case.generators.loc["G1@bus1"]
    >>> float(g.p_min), float(g.p_max), float(g.xi), float(g.beta), int(g.bus)
    (0.0, 80.0, 0.02, 2.0, 1)
    """
    if piecewise not in {"error", "fit"}:
        raise CaseError(f"unknown choice {piecewise!r}; use 'error' or 'fit'", field="piecewise")
    ppc, default_name, where, said = _resolve(source)
    return _grid_case(ppc, name or default_name, where, dynamics, piecewise, said)


# ---------------------------------------------------------------- sources


def _resolve(source: Any) -> tuple[dict[str, Any], str, str, list[dict[str, str]]]:
    if type(source).__name__ == "pandapowerNet":
        return _from_pandapower(source)
    if isinstance(source, Mapping):
        if _PANDAPOWER_KEYS <= set(source):  # to_mpc(net)["mpc"] of a pandapower network
            mpc, said = _undo_pandapower_delta(dict(source), _PANDAPOWER_DELTA)
            return mpc, str(source.get("name", "case")), "pandapower's to_mpc case dict", said
        return dict(source), str(source.get("name", "case")), "PYPOWER case dict", []
    if isinstance(source, (str, Path)):
        text = str(source)
        if isinstance(source, str) and text in grid_case_names():
            path = data_path(f"cases/{text}.m")
            ppc, _ = _from_m_file(path)
            return ppc, text, f"shipped case {text} ({path.name})", []
        path = Path(source)
        if path.suffix.lower() == ".m":
            if not path.is_file():
                raise CaseError(f"no such file: {path}", field="case")
            ppc, fname = _from_m_file(path)
            return ppc, fname or path.stem, f"MATPOWER file {path}", []
        raise CaseError(
            f"no shipped case or MATPOWER .m file named {text!r}; shipped: "
            f"{', '.join(grid_case_names())}",
            field="case",
        )
    raise CaseError(f"cannot read a grid case from {type(source).__name__}", field="case")


def _from_m_file(path: Path) -> tuple[dict[str, Any], str]:
    try:
        frames = CaseFrames(str(path))
    except Exception as exc:  # the parser raises whatever its regular expressions meet
        raise CaseError(f"cannot parse the MATPOWER file: {exc}", field=str(path)) from exc
    ppc: dict[str, Any] = {}
    for key in ("baseMVA", "bus", "gen", "branch", "gencost"):
        if key not in frames.attributes:
            continue
        value = getattr(frames, key)
        ppc[key] = value.to_numpy(dtype=float) if isinstance(value, pd.DataFrame) else value
    return ppc, str(getattr(frames, "name", "") or "").strip()


def _from_pandapower(net: Any) -> tuple[dict[str, Any], str, str, list[dict[str, str]]]:
    try:  # pandapower is heavy and optional (the "grid" extra): imported only here
        from pandapower.converter.matpower.to_mpc import to_mpc  # noqa: PLC0415, RUF100
    except ImportError as exc:
        raise CaseError(
            'reading a pandapower network needs pandapower: pip install "dispatch[grid]"',
            field="case",
        ) from exc
    try:
        mpc = to_mpc(net, init="flat")["mpc"]
    except Exception as exc:  # pandapower's converter checks the network itself
        raise CaseError(f"pandapower could not convert the network: {exc}", field="case") from exc
    delta = float(getattr(net, "_options", {}).get("delta", 0.0) or 0.0)
    mpc, said = _undo_pandapower_delta(dict(mpc), delta)
    said.extend(_pandapower_notes(net))
    name = str(getattr(net, "name", "") or "pandapower network")
    return mpc, name, "pandapower network", said


def _pandapower_notes(net: Any) -> list[dict[str, str]]:
    """What pandapower's converter did to the network's elements that a reader should know."""
    notes = []
    for element, role in (("ext_grid", "external grid"), ("sgen", "static generator")):
        table = getattr(net, element, None)
        if table is None or len(table) == 0:
            continue
        live = table["in_service"].to_numpy(bool)
        if "controllable" in table.columns:
            fixed = live & ~table["controllable"].fillna(False).to_numpy(bool)
        else:  # pandapower's default: an ext_grid is a unit, a sgen is not
            fixed = live & (element == "sgen")
        if element == "ext_grid" and live.any():
            buses = ", ".join(str(int(b)) for b in table["bus"][live])
            notes.append({"unit": "", "what": f"{int(live.sum())} {role}(s) at pandapower "
                          f"bus index {buses}",
                          "action": "a unit each (a gen row of the converted case), with the "
                          "element's max_p_mw/min_p_mw as limits"})  # fmt: skip
        elif fixed.any():
            total = float(table["p_mw"].to_numpy(float)[fixed].sum())
            notes.append({"unit": "", "what": f"{int(fixed.sum())} non-controllable {role}s "
                          f"({total:.6g} MW in all)", "action": "netted off their buses' "
                          "demand by pandapower's converter: not players"})  # fmt: skip
    return notes


def _undo_pandapower_delta(
    mpc: dict[str, Any], delta: float
) -> tuple[dict[str, Any], list[dict[str, str]]]:
    """The case with pandapower's OPF tolerance taken off its P limits, and the note saying so.

    pandapower's converter widens every P limit by ``delta`` (1e-10 MW by default), so a
    lower limit of 0 would read as a negative one (storage) and a fixed output
    ``[p - delta, p + delta]`` as a range; both are put back: ``PMIN + delta``,
    ``PMAX - delta``, a range no wider than ``2·delta`` collapsing to its middle.
    """
    if not delta > 0 or "gen" not in mpc:
        return mpc, []
    gen = np.array(mpc["gen"], dtype=float, ndmin=2)
    lo, hi = gen[:, idx_gen.PMIN], gen[:, idx_gen.PMAX]
    wide = hi - lo > 2 * delta * (1 + 1e-6)
    point = ~wide & (hi >= lo)
    mid = 0.5 * (lo + hi)
    gen[:, idx_gen.PMIN] = np.where(wide, lo + delta, np.where(point, mid, lo))
    gen[:, idx_gen.PMAX] = np.where(wide, hi - delta, np.where(point, mid, hi))
    mpc["gen"] = gen
    note = {"unit": "", "what": f"pandapower's converter widens P limits by {delta:g} MW",
            "action": "undone (PMIN + delta, PMAX - delta; a range of 2 delta: its middle)"}  # fmt: skip
    return mpc, [note]


# ---------------------------------------------------------------- mapping


def _matrix(ppc: Mapping[str, Any], key: str) -> np.ndarray:
    if key not in ppc or ppc[key] is None:
        raise CaseError(f"the case has no {key} matrix", field=key)
    try:
        arr = np.array(ppc[key], dtype=float, ndmin=2)
    except (TypeError, ValueError) as exc:
        raise CaseError(f"the {key} matrix is not numeric: {exc}", field=key) from exc
    if arr.ndim != 2 or arr.shape[1] < _REQUIRED[key]:
        raise CaseError(
            f"the {key} matrix needs at least {_REQUIRED[key]} columns, got shape {arr.shape}",
            field=key,
        )
    return arr


def _ids(values: np.ndarray) -> np.ndarray:
    """Bus numbers as integers when they are whole (as MATPOWER's are), else as floats."""
    values = np.asarray(values, dtype=float)
    return values.astype(np.int64) if np.all(values == np.round(values)) else values


def _check_finite(values: np.ndarray, field_name: str, labels: list[str], units: bool) -> None:
    """Refuse a missing or infinite value; ``labels`` name the rows (generators if ``units``)."""
    bad = ~np.isfinite(values)
    if bad.any():
        pos = int(np.flatnonzero(bad)[0])
        if units:
            raise CaseError(f"{values[pos]!r} is not a finite number", field=field_name,
                            generator=labels[pos])  # fmt: skip
        raise CaseError(f"{labels[pos]}: {values[pos]!r} is not a finite number", field=field_name)


def _polynomial(row: np.ndarray, gen: str) -> tuple[float, float, float, list[str]]:
    """``(alpha, beta, xi)`` of one polynomial gencost row, and what was noted."""
    n = int(row[idx_cost.NCOST]) if np.isfinite(row[idx_cost.NCOST]) else -1
    coeffs = row[idx_cost.COST : idx_cost.COST + max(n, 0)]
    if n < 0 or coeffs.size < n:
        raise CaseError(f"NCOST = {n} but only {coeffs.size} coefficients are given",
                        field="gencost", generator=gen)  # fmt: skip
    if not np.all(np.isfinite(coeffs)):
        raise CaseError("a cost coefficient is not finite", field="gencost", generator=gen)
    said: list[str] = []
    if n > 3:
        if np.any(coeffs[: n - 3] != 0):
            raise CaseError(
                f"a polynomial cost of degree {n - 1} is not supported (the table holds "
                "quadratic costs)",
                field="gencost",
                generator=gen,
            )
        said.append(f"polynomial cost with NCOST = {n} and zero leading coefficients")
        coeffs = coeffs[n - 3 :]
    c = np.concatenate([np.zeros(3 - coeffs.size), coeffs])
    xi, beta, alpha = (float(v) for v in c)
    if xi < 0:
        raise CaseError(
            f"the cost is concave (c2 = {xi:g} $/MW²h < 0); the dispatch game needs convex costs",
            field="gencost",
            generator=gen,
        )
    return alpha, beta, xi, said


def _piecewise_fit(row: np.ndarray, gen: str) -> tuple[float, float, float, float]:
    """Least-squares convex quadratic through a piecewise-linear cost's breakpoints."""
    n = int(row[idx_cost.NCOST])
    points = row[idx_cost.COST : idx_cost.COST + 2 * n]
    if n < 2 or points.size < 2 * n or not np.all(np.isfinite(points)):
        raise CaseError(f"a piecewise-linear cost needs {max(n, 2)} finite (p, f) points",
                        field="gencost", generator=gen)  # fmt: skip
    p, f = points[0::2], points[1::2]
    design = np.column_stack([np.ones_like(p), p, p * p])
    fit = optimize.lsq_linear(design, f, bounds=([-np.inf, -np.inf, 0.0], [np.inf] * 3),
                              method="bvls")  # fmt: skip
    alpha, beta, xi = (float(v) for v in fit.x)
    return alpha, beta, xi, float(np.max(np.abs(design @ fit.x - f)))


def _grid_case(
    ppc: Mapping[str, Any],
    name: str,
    where: str,
    dynamics: Any,
    piecewise: str,
    said: list[dict[str, str]],
) -> GridCase:
    if "baseMVA" not in ppc:
        raise CaseError("the case has no baseMVA", field="baseMVA")
    try:
        base_mva = float(np.asarray(ppc["baseMVA"], dtype=float).reshape(-1)[0])
    except (TypeError, ValueError, IndexError) as exc:
        raise CaseError(f"baseMVA is not a number: {exc}", field="baseMVA") from exc
    if not math.isfinite(base_mva) or base_mva <= 0:
        raise CaseError(f"baseMVA = {base_mva!r} must be a finite number > 0", field="baseMVA")
    bus = _matrix(ppc, "bus")
    gen = _matrix(ppc, "gen")
    branch = _matrix(ppc, "branch")
    gencost = _matrix(ppc, "gencost")
    notes: list[dict[str, str]] = list(said)
    defaults: list[dict[str, Any]] = []

    def note(unit: str, what: str, action: str) -> None:
        notes.append({"unit": unit, "what": what, "action": action})

    # buses
    bus_ids = bus[:, idx_bus.BUS_I]
    bus_labels = [f"bus row {k + 1}" for k in range(bus.shape[0])]
    for col, label in ((idx_bus.BUS_I, "BUS_I"), (idx_bus.BUS_TYPE, "BUS_TYPE"),
                       (idx_bus.PD, "PD"), (idx_bus.GS, "GS")):  # fmt: skip
        _check_finite(bus[:, col], f"bus.{label}", bus_labels, False)
    if len(np.unique(bus_ids)) != len(bus_ids):
        dup = pd.Series(bus_ids)[pd.Series(bus_ids).duplicated()].iloc[0]
        raise CaseError(f"bus number {dup:g} appears twice", field="bus.BUS_I")
    position = {float(b): k for k, b in enumerate(bus_ids)}
    isolated = bus[:, idx_bus.BUS_TYPE] == idx_bus.NONE

    # generators
    ng = gen.shape[0]
    if ng == 0:
        raise CaseError("the case has no generator", field="gen")
    gen_bus = gen[:, idx_gen.GEN_BUS]
    _check_finite(gen_bus, "gen.GEN_BUS", [f"gen row {k + 1}" for k in range(ng)], False)
    names = [f"G{k + 1}@bus{int(b) if float(b).is_integer() else b}" for k, b in enumerate(gen_bus)]
    for k, b in enumerate(gen_bus):
        if float(b) not in position:
            raise CaseError(f"bus {b:g} is not in the bus matrix", field="gen.GEN_BUS",
                            generator=names[k])  # fmt: skip
    for col, label in ((idx_gen.PG, "PG"), (idx_gen.GEN_STATUS, "GEN_STATUS"),
                       (idx_gen.PMAX, "PMAX"), (idx_gen.PMIN, "PMIN")):  # fmt: skip
        _check_finite(gen[:, col], f"gen.{label}", names, True)
    if gencost.shape[0] < ng:
        raise CaseError(
            f"the gencost matrix has {gencost.shape[0]} rows for {ng} generators", field="gencost"
        )
    if gencost.shape[0] > ng:
        note("", f"gencost has {gencost.shape[0]} rows for {ng} generators (reactive costs)",
             "rows beyond the first ng ignored: the dispatch has no reactive power")  # fmt: skip
    at_isolated = np.array([isolated[position[float(b)]] for b in gen_bus])
    status_on = gen[:, idx_gen.GEN_STATUS] > 0
    for k in np.flatnonzero(~status_on):
        note(names[k], "out of service (GEN_STATUS = 0)", "left out")
    for k in np.flatnonzero(status_on & at_isolated):
        note(names[k], "at an isolated bus (BUS_TYPE = 4)", "left out")
    on = np.flatnonzero(status_on & ~at_isolated)
    if on.size == 0:
        raise CaseError("the case has no in-service generator", field="gen.GEN_STATUS")

    rows: list[dict[str, Any]] = []
    for k in on:
        g, unit = gen[k], names[k]
        p_min, p_max = float(g[idx_gen.PMIN]), float(g[idx_gen.PMAX])
        if p_max < p_min:
            raise CaseError(f"PMAX = {p_max:g} MW is below PMIN = {p_min:g} MW",
                            field="gen.PMAX", generator=unit)  # fmt: skip
        cost = gencost[k]
        model = cost[idx_cost.MODEL]
        if model == idx_cost.POLYNOMIAL:
            alpha, beta, xi, said = _polynomial(cost, unit)
            for what in said:
                note(unit, what, "read as a quadratic")
        elif model == idx_cost.PW_LINEAR:
            if piecewise == "error":
                raise CaseError(
                    "piecewise-linear costs are not supported; read_case(..., "
                    "piecewise='fit') fits a convex quadratic",
                    field="gencost",
                    generator=unit,
                )
            alpha, beta, xi, worst = _piecewise_fit(cost, unit)
            note(unit, f"piecewise-linear cost of {int(cost[idx_cost.NCOST])} points",
                 f"replaced by its least-squares convex quadratic (largest deviation "
                 f"{worst:.4g} $/h)")  # fmt: skip
        else:
            raise CaseError(f"unknown cost model {model:g} (1: piecewise linear, 2: polynomial)",
                            field="gencost.MODEL", generator=unit)  # fmt: skip
        if np.any(np.nan_to_num(cost[[idx_cost.STARTUP, idx_cost.SHUTDOWN]], nan=0.0) != 0):
            note(unit, "start-up or shut-down cost given", "ignored: a dispatch commits no unit")
        if p_min == p_max == 0:
            note(unit, "no capacity (p_min = p_max = 0 MW)",
                 "kept at 0 MW: an outage that stays in the communication graph")  # fmt: skip
        elif p_min == p_max:
            note(unit, f"fixed output (p_min = p_max = {p_min:g} MW)",
                 f"kept: it produces {p_min:g} MW whatever the price")  # fmt: skip
        elif p_max == 0 and p_min < 0:
            note(unit, f"dispatchable load (p_min = {p_min:g} MW < p_max = 0)",
                 "kept: its output is a consumption between |p_min| and 0 MW")  # fmt: skip
        elif p_min < 0:
            note(unit, f"negative p_min = {p_min:g} MW (storage or pumping)",
                 "kept: its output may be negative (consumption)")  # fmt: skip
        if xi == 0 and p_min < p_max:
            what = "zero cost (xi = beta = 0)" if beta == 0 else "linear cost (xi = 0)"
            note(unit, f"{what}: no cost curvature", _CURVATURE)
        pg = float(g[idx_gen.PG])
        p0 = min(max(pg, p_min), p_max)
        if p0 != pg:
            note(unit, f"PG = {pg:g} MW lies outside [{p_min:g}, {p_max:g}] MW",
                 f"P0 = {p0:g} MW (PG clipped into the box)")  # fmt: skip
        capacity = max(abs(p_min), abs(p_max))
        m_base = float(g[idx_gen.MBASE]) if g.size > idx_gen.MBASE else math.nan
        if math.isfinite(m_base) and m_base > 0 and m_base >= capacity:
            s_n = m_base
        else:
            if capacity > 0:
                s_n = capacity / RATED_POWER_FACTOR
                why = (f"max(|PMIN|, |PMAX|) / {RATED_POWER_FACTOR:g} (rated power factor "
                       f"{RATED_POWER_FACTOR:g} assumed)")  # fmt: skip
            else:
                s_n = base_mva
                why = "baseMVA (the unit has no capacity)"
            given = f"mBase = {m_base:g} MVA" + (
                f" is below the unit's capacity {capacity:g} MW" if m_base > 0 else " is no rating"
            )
            defaults.append({"unit": unit, "column": "S_n", "value": s_n,
                             "source": f"{given}; S_n = {why}"})  # fmt: skip
        rows.append({"name": unit, "alpha": alpha, "beta": beta, "xi": xi, "P0": p0,
                     "p_min": p_min, "p_max": p_max, "S_n": s_n,
                     "bus": gen_bus[k]})  # fmt: skip
    units = pd.DataFrame.from_records(rows).set_index("name", drop=False)

    # demand and branches
    demand = np.where(isolated, 0.0, bus[:, idx_bus.PD] + bus[:, idx_bus.GS])
    for k in np.flatnonzero(isolated & ((bus[:, idx_bus.PD] != 0) | (bus[:, idx_bus.GS] != 0))):
        note(f"bus {bus_ids[k]:g}", "demand at an isolated bus (BUS_TYPE = 4)", "left out")
    for k in np.flatnonzero(~isolated & (bus[:, idx_bus.GS] != 0)):
        note(f"bus {bus_ids[k]:g}", f"shunt conductance GS = {bus[k, idx_bus.GS]:g} MW",
             "counted as demand, as MATPOWER's DC model does")  # fmt: skip
    branch_labels = [f"branch {k + 1}" for k in range(branch.shape[0])]
    for col, label in ((idx_brch.F_BUS, "F_BUS"), (idx_brch.T_BUS, "T_BUS"),
                       (idx_brch.BR_X, "BR_X"), (idx_brch.BR_STATUS, "BR_STATUS")):  # fmt: skip
        _check_finite(branch[:, col], f"branch.{label}", branch_labels, False)
    for k, (f, t) in enumerate(branch[:, [idx_brch.F_BUS, idx_brch.T_BUS]]):
        for end in (f, t):
            if float(end) not in position:
                raise CaseError(f"{branch_labels[k]}: bus {end:g} is not in the bus matrix",
                                field="branch")  # fmt: skip
    rate = np.nan_to_num(branch[:, idx_brch.RATE_A], nan=0.0)
    branches = pd.DataFrame(
        {
            "from_bus": _ids(branch[:, idx_brch.F_BUS]),
            "to_bus": _ids(branch[:, idx_brch.T_BUS]),
            "x_pu": branch[:, idx_brch.BR_X],
            "rate_a_mva": np.where(rate > 0, rate, np.inf),
            "in_service": branch[:, idx_brch.BR_STATUS] > 0,
        },
        index=pd.RangeIndex(1, branch.shape[0] + 1, name="branch"),
    )
    live = branches["in_service"].to_numpy()
    for k in np.flatnonzero(live & (branches["x_pu"].to_numpy() < 0)):
        note(branch_labels[k], f"negative reactance x = {branches['x_pu'].iloc[k]:g} pu "
             "(series compensation)", "|x| used as its electrical distance")  # fmt: skip
    for k in np.flatnonzero(live & (branches["x_pu"].to_numpy() == 0)):
        note(branch_labels[k], "zero reactance", "its two buses are one for the demand rule")
    unit_bus_pos = np.array([position[float(b)] for b in units["bus"]], dtype=int)
    d, served = _allocate_demand(
        demand, np.array([position[float(b)] for b in branches["from_bus"]], dtype=int)[live],
        np.array([position[float(b)] for b in branches["to_bus"]], dtype=int)[live],
        np.abs(branches["x_pu"].to_numpy()[live]), unit_bus_pos, ~isolated, bus_ids,
    )  # fmt: skip
    units["d"] = d
    buses = pd.DataFrame(
        {
            "type": bus[:, idx_bus.BUS_TYPE].astype(int),
            "pd_mw": bus[:, idx_bus.PD],
            "gs_mw": bus[:, idx_bus.GS],
            "demand_mw": demand,
            "served_by": [", ".join(units.index[s]) for s in served],
        },
        index=pd.Index(_ids(bus_ids), name="bus"),
    )

    # dynamics, then the validated table
    s_n_defaults = [r for r in defaults if r["column"] == "S_n"]
    units, used = apply_dynamics(units, dynamics, s_n_defaults=s_n_defaults)
    defaults = [r for r in defaults if r["column"] != "S_n"] + used
    generators = validate_table(units[list(COLUMN_NAMES)])
    generators["S_n"] = units["S_n"].to_numpy(float)
    generators["bus"] = _ids(units["bus"].to_numpy(float))
    bad_sn = generators["S_n"] <= 0
    if bad_sn.any():
        unit = str(generators.index[bad_sn][0])
        raise CaseError("S_n must be > 0 MVA", field="dynamics.S_n", generator=unit)

    # market: price-taking at the least-cost dispatch's marginal price
    lam = least_cost_price(generators)
    if lam < 0:
        note("", f"the least-cost marginal price is negative ({lam:g} $/MWh)",
             "kept as p0: it follows from the case's own costs")  # fmt: skip
    matpower = {"baseMVA": base_mva, "bus": bus, "gen": gen, "branch": branch, "gencost": gencost}
    return GridCase(
        name=name,
        base_mva=base_mva,
        generators=generators,
        buses=buses,
        branches=branches,
        market={"p0": lam, "a": 0.0},
        notes=pd.DataFrame.from_records(notes, columns=["unit", "what", "action"]),
        defaults_used=pd.DataFrame.from_records(
            defaults, columns=["unit", "column", "value", "source"]
        ),
        matpower=matpower,
        source=where,
    )


def least_cost_price(table: pd.DataFrame) -> float:
    """λ in $/MWh: the system marginal price of a table's least-cost dispatch.

    The least-cost dispatch is the dispatch game's equilibrium with a = 0 and
    p0 = 0, where every unit's condition reads ``c_i′(y_i) = −μ``: λ = −μ*.

    Parameters
    ----------
    table : pandas.DataFrame
        A validated generator table (its cost, demand and limit columns are used).

    Returns
    -------
    float
        λ in $/MWh.

    Raises
    ------
    InfeasibleError
        The total demand lies outside ``[Σ p_min, Σ p_max]``.

    Examples
    --------
    >>> round(least_cost_price(read_case("case14").generators), 6)
    39.016168
    """
    market = market_from_table(table, 0.0, 0.0)
    _, mu = solve_dispatch(market, table["p_min"], table["p_max"], table["d"])
    return float(-mu) + 0.0


def _allocate_demand(
    demand: np.ndarray,
    from_pos: np.ndarray,
    to_pos: np.ndarray,
    x_abs: np.ndarray,
    unit_bus: np.ndarray,
    live_bus: np.ndarray,
    bus_ids: np.ndarray,
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Each bus's demand to its electrically nearest units; ties split evenly.

    Returns each unit's demand (MW) and, per bus, the positions of the units serving it.
    """
    n = demand.size
    keep = (from_pos != to_pos) & live_bus[from_pos] & live_bus[to_pos]
    i, j = np.minimum(from_pos, to_pos)[keep], np.maximum(from_pos, to_pos)[keep]
    x = x_abs[keep]
    # parallel branches: their reactances combine in parallel (a zero x joins the buses)
    pairs = pd.DataFrame({"i": i, "j": j, "y": np.where(x > 0, 1.0 / np.where(x > 0, x, 1.0),
                                                        np.inf)})  # fmt: skip
    merged = pairs.groupby(["i", "j"], sort=False)["y"].sum()
    weight = (1.0 / merged.to_numpy()).astype(float)  # inf susceptance -> 0 distance
    ii = merged.index.get_level_values("i").to_numpy(int)
    jj = merged.index.get_level_values("j").to_numpy(int)
    graph = sparse.csr_matrix((weight, (ii, jj)), shape=(n, n))  # explicit zeros stay edges
    sources = np.unique(unit_bus)
    src_of_unit = np.searchsorted(sources, unit_bus)
    count = np.bincount(src_of_unit, minlength=sources.size)  # units at each source bus
    nearest, _, label = dijkstra(
        graph, directed=False, indices=sources, min_only=True, return_predecessors=True
    )
    loaded = demand != 0
    unreached = loaded & ~np.isfinite(nearest)
    if unreached.any():
        k = int(np.flatnonzero(unreached)[0])
        raise CaseError(
            f"bus {bus_ids[k]:g} carries {demand[k]:g} MW but no in-service generator is "
            "connected to it",
            field="bus.PD",
        )
    # One multi-source search labels each bus with a nearest source. A tie anywhere shows
    # as a tight edge (on a shortest path) between buses of different labels; only then
    # are the sources' distances computed one by one, in blocks (memory O(block·buses)).
    edges = graph.tocoo()  # upper triangle, explicit zero weights kept
    u = np.concatenate([edges.row, edges.col])
    v = np.concatenate([edges.col, edges.row])
    w = np.concatenate([edges.data, edges.data])
    reach = np.isfinite(nearest[u]) & np.isfinite(nearest[v])
    tight = reach & (nearest[u] + w <= nearest[v] * (1.0 + _TIE_RTOL))
    if np.any(tight & (label[u] != label[v])):
        blocks = []
        for start in range(0, sources.size, _DIJKSTRA_BLOCK):
            block = sources[start : start + _DIJKSTRA_BLOCK]
            dist = dijkstra(graph, directed=False, indices=block)
            near = np.isfinite(dist) & (dist <= nearest * (1.0 + _TIE_RTOL)) & loaded[None, :]
            blocks.append(sparse.csr_matrix(near, dtype=float))
        tie = sparse.vstack(blocks).tocsr()  # (sources, buses)
    else:
        hit = np.flatnonzero(loaded)
        rows = np.searchsorted(sources, label[hit])
        tie = sparse.csr_matrix((np.ones(hit.size), (rows, hit)), shape=(sources.size, n))
    units_per_bus = tie.T @ count  # units sharing each bus's demand
    share = np.where(units_per_bus > 0, demand / np.maximum(units_per_bus, 1), 0.0)
    d = (tie @ share)[src_of_unit]  # each unit at a source gets that source's shares
    by_bus = tie[src_of_unit].tocsc()  # (units, buses)
    served = [np.sort(by_bus.indices[by_bus.indptr[b] : by_bus.indptr[b + 1]]) for b in range(n)]
    return d, served


# ---------------------------------------------------------------- writing


def dc_opf_dispatch(case: GridCase) -> pd.Series:
    """The dispatch of PYPOWER's DC OPF of a case with every branch rating removed.

    Without line limits the DC OPF is the least-cost dispatch, which the
    price-taking equilibrium (``a = 0``) must equal: an outside check.

    Parameters
    ----------
    case : GridCase
        A case read by :func:`read_case`.

    Returns
    -------
    pandas.Series
        PG (MW) of each in-service unit, indexed like ``case.generators``.

    Raises
    ------
    SolverError
        PYPOWER's solver reports no success.

    Examples
    --------
    >>> case = read_case("case14")
    >>> round(float(dc_opf_dispatch(case).sum()), 6) == round(case.total_demand_mw, 6)
    True
    """
    branch = np.array(case.matpower["branch"], dtype=float)
    branch[:, idx_brch.RATE_A] = 0.0  # 0: unlimited
    unlimited = {**case.matpower, "branch": branch}
    return rundcopf_with_limits(unlimited, case.generators.index, tolerance=1e-12).dispatch
