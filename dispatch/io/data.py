"""The shipped data files: one loader for a source checkout and an installed wheel.

In a checkout the files sit in ``data/`` at the repository root; a wheel installs
the same folder as ``dispatch/_data``. Every reader of shipped data goes through
:func:`data_path`.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["data_path", "shipped_scenarios"]


def data_path(name: str = "") -> Path:
    """Path of a shipped data file, from an installed wheel or a source checkout.

    Parameters
    ----------
    name : str, optional
        A file (or folder) inside the data folder, e.g. ``"cases/case14.m"``;
        empty: the data folder itself.

    Examples
    --------
    >>> data_path("seed_table.csv").name
    'seed_table.csv'
    >>> data_path("cases/case14.m").is_file()
    True
    """
    packaged = resources.files("dispatch").joinpath("_data")
    base = (
        Path(str(packaged)) if packaged.is_dir() else Path(__file__).resolve().parents[2] / "data"
    )
    return base / name if name else base


def shipped_scenarios() -> list[str]:
    """Names of the shipped scenarios (the ``.json`` files of the data folder).

    Examples
    --------
    >>> shipped_scenarios()
    ['formation', 'seed', 'seed-text-demand']
    """
    return sorted(p.stem for p in data_path().glob("*.json"))


#: MATPOWER's names of the grid cases shipped in ``data/cases``.
SHIPPED_CASES: tuple[str, ...] = ("case14", "case30", "case39", "case57", "case118", "case300")
