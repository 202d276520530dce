"""Writing MATPOWER ``.m`` case files, exactly, from PYPOWER case dicts; PYPOWER's DC OPF.

The shipped cases in ``data/cases`` are written by :func:`write_pypower_cases`
from the cases of the PYPOWER package (see ``data/cases/README.md``).
:func:`rundcopf_with_limits` runs PYPOWER's DC OPF of a case with its ratings,
the outside check of the equilibrium with line limits.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import import_module, metadata
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from pypower import idx_bus, idx_gen
from pypower.api import ppoption, rundcopf

from dispatch.errors import CaseError, SolverError
from dispatch.io.data import SHIPPED_CASES

__all__ = ["DcOpf", "rundcopf_with_limits", "write_matpower", "write_pypower_cases"]



@dataclass(frozen=True)
class DcOpf:
    """PYPOWER's DC OPF of a case.

    Attributes
    ----------
    dispatch : pandas.Series
        ``PG`` (MW) per unit.
    lmp : pandas.Series
        ``LAM_P`` ($/MWh) per bus number.
    cost_per_h : float
        The objective ``f`` ($/h).
    """

    dispatch: pd.Series
    lmp: pd.Series
    cost_per_h: float


def rundcopf_with_limits(ppc: Mapping[str, Any], units: Any, tolerance: float = 1e-10) -> DcOpf:
    """PYPOWER's ``rundcopf`` of a case dict with its branch ratings as given.

    Parameters
    ----------
    ppc : dict
        A PYPOWER case (``GridCase.matpower``).
    units : pandas.Index
        The units' names ``G<k>@bus<b>`` (k: the row of the gen matrix, 1-based).
    tolerance : float, default 1e-10
        PYPOWER's interior-point tolerances (gradient, complementarity, cost,
        feasibility) and its allowed violation.

    Returns
    -------
    DcOpf

    Raises
    ------
    SolverError
        PYPOWER's solver reports no success.

    Examples
    --------
    >>> from dispatch.io.cases import read_case
    >>> case = read_case("pglib_opf_case5_pjm")
    >>> round(rundcopf_with_limits(case.matpower, case.generators.index).cost_per_h, 2)
    17479.9
    """
    case = {k: (np.array(v, dtype=float) if isinstance(v, np.ndarray) else v)
            for k, v in ppc.items()}  # fmt: skip
    options = ppoption(VERBOSE=0, OUT_ALL=0, OPF_VIOLATION=tolerance, PDIPM_GRADTOL=tolerance,
                       PDIPM_COMPTOL=tolerance, PDIPM_COSTTOL=tolerance,
                       PDIPM_FEASTOL=tolerance)  # fmt: skip
    result = rundcopf(case, options)
    if not result["success"]:
        raise SolverError("PYPOWER's DC OPF did not converge", field="case")
    rows = [int(str(n).split("@")[0][1:]) - 1 for n in units]
    bus = result["bus"]
    return DcOpf(
        dispatch=pd.Series(result["gen"][rows, idx_gen.PG], index=units, name="p_mw"),
        lmp=pd.Series(bus[:, idx_bus.LAM_P], index=pd.Index(bus[:, idx_bus.BUS_I], name="bus")),
        cost_per_h=float(result["f"]),
    )

_HEADERS = {
    "bus": "bus_i type Pd Qd Gs Bs area Vm Va baseKV zone Vmax Vmin lam_P lam_Q mu_Vmax mu_Vmin",
    "gen": "bus Pg Qg Qmax Qmin Vg mBase status Pmax Pmin Pc1 Pc2 Qc1min Qc1max Qc2min Qc2max "
    "ramp_agc ramp_10 ramp_30 ramp_q apf mu_Pmax mu_Pmin mu_Qmax mu_Qmin",
    "branch": "fbus tbus r x b rateA rateB rateC ratio angle status angmin angmax Pf Qf Pt Qt "
    "mu_Sf mu_St mu_angmin mu_angmax",
    "gencost": "2 startup shutdown n c(n-1) ... c0  (1 startup shutdown n x1 y1 ... xn yn)",
}


def _number(value: float) -> str:
    v = float(value)
    if math.isnan(v):
        return "NaN"
    if math.isinf(v):
        return "Inf" if v > 0 else "-Inf"
    if v.is_integer() and abs(v) < 1e15:
        return str(int(v))
    return repr(v)


def write_matpower(
    case: Mapping[str, Any], path: str | Path, name: str | None = None, comment: str = ""
) -> Path:
    """Write a PYPOWER case dict as a MATPOWER ``.m`` file (version 2).

    Numbers are written exactly (shortest round-trip form), so reading the file
    back gives the same matrices.

    Parameters
    ----------
    case : dict
        ``baseMVA``, ``bus``, ``gen``, ``branch`` and (optionally) ``gencost``.
    path : path
        The file to write; its stem is the function name unless ``name`` is given.
    name : str, optional
    comment : str
        Lines written as ``%`` comments after the function line.

    Returns
    -------
    pathlib.Path

    Examples
    --------
    >>> import tempfile, pypower.case9
    >>> folder = tempfile.mkdtemp()
    >>> p = write_matpower(pypower.case9.case9(), Path(folder) / "case9.m")
    >>> from dispatch.io.cases import read_case
    >>> read_case(p).n_units
    3
    """
    path = Path(path)
    fname = name or path.stem
    if not re.fullmatch(r"[A-Za-z]\w*", fname):
        raise CaseError(f"{fname!r} is not a MATPOWER function name", field="name")
    lines = [f"function mpc = {fname}"]
    lines += [f"%{line}" if line else "%" for line in comment.splitlines()]
    lines += ["", "%% MATPOWER Case Format : Version 2", "mpc.version = '2';", "",
              "%% system MVA base", f"mpc.baseMVA = {_number(case['baseMVA'])};"]  # fmt: skip
    for key in ("bus", "gen", "branch", "gencost"):
        if key not in case or case[key] is None:
            continue
        arr = np.array(case[key], dtype=float, ndmin=2)
        lines += ["", f"%% {key} data", "%\t" + "\t".join(_HEADERS[key].split()[: arr.shape[1]])
                  if key != "gencost" else "%\t" + _HEADERS[key], f"mpc.{key} = ["]  # fmt: skip
        lines += ["\t" + "\t".join(_number(v) for v in row) + ";" for row in arr]
        lines.append("];")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def write_pypower_cases(folder: str | Path) -> list[Path]:
    """Write the shipped cases from the installed PYPOWER's own case functions.

    This is how ``data/cases/*.m`` are made (see ``data/cases/README.md``):

    ``python -c "from dispatch.io.matpower import write_pypower_cases; write_pypower_cases('data/cases')"``

    Parameters
    ----------
    folder : str or pathlib.Path
        Where to write ``<case>.m`` for each shipped case; created if missing.

    Returns
    -------
    list of pathlib.Path
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    version = metadata.version("PYPOWER")
    written = []
    for case in SHIPPED_CASES:
        module = import_module(f"pypower.{case}")
        ppc = getattr(module, case)()
        title = (getattr(module, case).__doc__ or "").strip().splitlines()[0]
        comment = (
            f"{case.upper()}  {title}\n"
            f"   Written from PYPOWER {version} (pypower.{case}) by "
            "dispatch.io.matpower.write_pypower_cases.\n"
            "   Provenance, citation and licence: README.md and LICENSE beside this file."
        )
        written.append(write_matpower(ppc, folder / f"{case}.m", case, comment))
    return written
