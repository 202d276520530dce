"""The ``dispatch`` command line: equilibrium, simulate, run, serve, scenarios.

Errors are one readable line on stderr and a non-zero exit status, never a
traceback: 2 for bad input, 1 for anything else.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import typing
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from dispatch.errors import DispatchError

__all__ = ["main"]


def _scenario_args(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument(
        "source",
        nargs="?",
        default=None,
        metavar=what,
        help="generator table (.csv/.json), scenario file or shipped name (default: seed)",
    )
    p.add_argument("--p0", type=float, help="price intercept p0 in $/MWh (default 80, assumed)")
    p.add_argument("--a", type=float, help="price slope a in $/MWh per MW (default 0.1, assumed)")


def _sim_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--horizon", type=float, help="simulated time in s")
    p.add_argument("--samples", type=int, help="output samples")
    p.add_argument("--estimator", choices=["transpose", "paper"], help="aggregate estimator")
    p.add_argument("--stop-early", action="store_true", help="stop once converged")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dispatch",
        description="Economic dispatch as an aggregative game: exact Cournot equilibria and "
        "distributed strategy-updating rules for turbine-governor units.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("equilibrium", help="the reference equilibrium of a table")
    _scenario_args(p, "TABLE")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p = sub.add_parser("simulate", help="simulate the distributed rule")
    _scenario_args(p, "TABLE")
    _sim_args(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p = sub.add_parser("run", help="simulate, compare with the equilibrium, write CSV and plots")
    _scenario_args(p, "SCENARIO")
    _sim_args(p)
    p.add_argument("--out", type=Path, help="output folder (default: ./dispatch-output/NAME)")
    p.add_argument("--quiet", action="store_true", help="no progress")
    p = sub.add_parser(
        "serve",
        help="start the HTTP service",
        description="Start the HTTP service. Every setting is a flag here and an environment "
        "variable (the flag wins); see the README's service section.",
    )
    _serve_args(p)
    sub.add_parser("scenarios", help="list the shipped scenarios")
    return parser


def _setting_type(annotation: Any) -> tuple[Any, list[str] | None]:
    """The argparse ``type`` and ``choices`` of a settings field (lists and keys as text)."""
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    origin = typing.get_origin(annotation)
    if origin is typing.Literal:
        return str, [str(a) for a in args]
    if origin is typing.Annotated:
        return _setting_type(args[0])
    if args and origin is not list:  # X | None
        return _setting_type(args[0])
    if annotation in (int, float):
        return annotation, None
    if annotation is Path:
        return Path, None
    return str, None  # str, SecretStr, comma-separated lists


def _serve_args(p: argparse.ArgumentParser) -> None:
    """One flag per field of :class:`api.settings.Settings`, with its description."""
    # The HTTP layer sits above the library: imported only to describe and run `serve`.
    from api.settings import Settings, env_name

    for name, info in Settings.model_fields.items():
        kind, choices = _setting_type(info.annotation)
        default = "" if info.is_required() else f" (default: {_default_text(info)})"
        text = (info.description or "").replace("%", "%%")
        p.add_argument(
            f"--{name.replace('_', '-')}",
            dest=name,
            type=kind,
            choices=choices,
            default=argparse.SUPPRESS,
            metavar=None if choices else name.split("_")[-1].upper(),
            help=f"{text}{default} [env {env_name(name)}]",
        )


def _default_text(info: Any) -> str:
    if info.default_factory is not None:
        value = info.default_factory()
        return ", ".join(map(str, value)) if isinstance(value, list) else str(value) or "none"
    return "none" if info.default is None else str(info.default)


def _load(args: argparse.Namespace) -> Any:
    from dispatch.scenario import load_scenario

    overrides = {"p0": args.p0, "a": args.a}
    return load_scenario(args.source, **{k: v for k, v in overrides.items() if v is not None})


def _sim_options(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "horizon_s": args.horizon,
        "samples": args.samples,
        "estimator": args.estimator,
        "stop_early": args.stop_early,
    }


def _cmd_equilibrium(args: argparse.Namespace) -> None:
    from dispatch.analysis import equilibrium

    scenario = _load(args)
    result = equilibrium(scenario)
    if args.json:
        print(json.dumps(result.to_dict()))
        return
    print(f"Scenario {scenario.name}: {scenario.n_players} units, method {result.method}")
    if scenario.kind == "dispatch":
        print(f"p0 = {scenario.market.p0:g} $/MWh, a = {scenario.market.a:g} $/MWh per MW")
        print(result.summary().to_string(float_format=lambda v: f"{v:.6f}"))
        print(f"multiplier mu* = {result.multiplier:.6f} $/MWh, price p = {result.price:.6f} $/MWh")
        if result.least_cost is not None:
            print(
                "least-cost (price-taking) system marginal price = "
                f"{result.least_cost.system_marginal_price:.6f} $/MWh"
            )
    else:
        print(result.dispatch.to_string(float_format=lambda v: f"{v:.6f}"))
    print(f"KKT residual = {result.kkt_residual:.3e}")


def _progress_printer(quiet: bool) -> Any:
    if quiet:
        return None
    state = {"next": 0.1, "start": time.perf_counter()}

    def report(t: float, horizon: float) -> None:
        # Long runs only: a line per tenth of the horizon after the first second.
        if t / horizon >= state["next"] and time.perf_counter() - state["start"] > 1.0:
            print(f"  simulated {t:.1f} of {horizon:.1f} s", file=sys.stderr, flush=True)
        while t / horizon >= state["next"]:
            state["next"] += 0.1

    return report


def _cmd_simulate(args: argparse.Namespace) -> None:
    from dispatch.simulate import simulate

    result = simulate(_load(args), **_sim_options(args))
    if args.json:
        print(json.dumps(result.to_dict(), default=_json_default))
        return
    _print_comparison(result)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(type(value).__name__)


def _print_comparison(result: Any) -> None:
    scenario = result.scenario
    print(f"Scenario {scenario.name}: {scenario.n_players} units, gains {result.gains.to_dict()}"
          f" ({result.gains_source})")  # fmt: skip
    table = result.comparison()
    formats = {c: (lambda v: f"{v:.2e}") for c in table.columns if c.startswith("error")}
    with pd.option_context("display.width", 120):
        print(table.to_string(formatters=formats, float_format=lambda v: f"{v:.6f}"))
    if result.price is not None:
        print(
            f"price: equilibrium {result.equilibrium.price:.6f} $/MWh, "
            f"simulated {result.price[-1]:.6f} $/MWh"
        )
    crit = result.criterion
    ttc = result.time_to_converge_s
    print(
        f"converged: {'yes' if result.converged else 'NO'} (tolerance {crit['tolerance']:g}; "
        f"output error {crit['output_error']:.2e}, multiplier error {crit['multiplier_error']:.2e},"
        f" balance error {crit['balance_error']:.2e})"
        + (f", within tolerance from t = {ttc:.2f} s" if ttc is not None else "")
    )
    print(f"stability report: {result.stability.verdict}, slowest decay rate "
          f"{result.stability.slowest_decay_rate:.4f} 1/s")  # fmt: skip


def _cmd_run(args: argparse.Namespace) -> None:
    from dispatch.plots import save_all
    from dispatch.simulate import simulate

    scenario = _load(args)
    result = simulate(scenario, progress=_progress_printer(args.quiet), **_sim_options(args))
    _print_comparison(result)
    out = args.out if args.out is not None else Path("dispatch-output") / scenario.name
    out.mkdir(parents=True, exist_ok=True)
    csv = result.to_csv(out / "trajectories.csv")
    (out / "summary.json").write_text(json.dumps(result.to_dict(), default=_json_default, indent=2))
    pngs = save_all(result, out)
    print(f"wrote {csv}, {out / 'summary.json'} and {len(pngs)} plots to {out}/")


def _cmd_serve(args: argparse.Namespace) -> None:
    try:
        import uvicorn
    except ImportError as exc:  # pragma: no cover - uvicorn is a dependency
        raise DispatchError("uvicorn is not installed", field="serve") from exc
    from pydantic import ValidationError

    from api.main import create_app, log_config
    from api.runtime import Runtime, StartupError
    from api.settings import Settings, env_name

    given = {k: v for k, v in vars(args).items() if k in Settings.model_fields}
    try:
        settings = Settings(**given)
    except ValidationError as exc:
        first = exc.errors()[0]
        name = str(first["loc"][0]) if first.get("loc") else "settings"
        raise DispatchError(
            f"invalid setting --{name.replace('_', '-')} / {env_name(name)}: {first['msg']}"
        ) from None
    # The store is checked before the server starts, so that a broken one stops it
    # with one line rather than a traceback from inside the server's startup.
    try:
        Runtime(settings).open_store().close()
    except StartupError as exc:
        raise DispatchError(str(exc)) from None
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        timeout_keep_alive=int(max(1, round(settings.keep_alive_s))),
        limit_concurrency=settings.max_connections,
        log_config=log_config(settings.log_level),
        log_level=settings.log_level,
    )


def _cmd_scenarios(args: argparse.Namespace) -> None:
    from dispatch.scenario import load_scenario, shipped_scenarios

    for name in shipped_scenarios():
        s = load_scenario(name)
        print(f"{name:20s} {s.n_players} players  {s.description}")


COMMANDS = {
    "equilibrium": _cmd_equilibrium,
    "simulate": _cmd_simulate,
    "run": _cmd_run,
    "serve": _cmd_serve,
    "scenarios": _cmd_scenarios,
}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``dispatch`` console script; returns the exit status."""
    args = _parser().parse_args(argv)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("default")
            warnings.showwarning = _warning_line  # type: ignore[assignment]
            COMMANDS[args.command](args)
    except DispatchError as exc:
        print(f"dispatch: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("dispatch: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except Exception as exc:  # one line, never a traceback
        print(f"dispatch: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    return 0


def _warning_line(message: Any, category: Any, filename: str, lineno: int, file: Any = None, line: Any = None) -> None:
    print(f"dispatch: warning: {message}", file=sys.stderr)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
