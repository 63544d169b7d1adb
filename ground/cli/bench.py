"""``ii bench``: benchmarks that print figures (they assert nothing about time)."""

from __future__ import annotations

import argparse
import importlib

# name -> (module, help).  Each module provides add_arguments(parser) and run(args) -> int.
BENCHES: dict[str, tuple[str, str]] = {
    "inference": (
        "ground.bench.inference",
        "nested sampling vs grid-quadrature oracle (and dynesty when installed): "
        "wall time, likelihood calls, log Z error and calibration over seeds",
    ),
    "measurements": (
        "ground.bench.measurements",
        "readings needed per inquiry strategy (ours, the paper's histogram, random, raster) "
        "over seeded scenes from the prior: median/mean/p90/max, converged, coverage, compute",
    ),
    "link": (
        "ground.bench.link",
        "a mission over Zenoh (router, edge, ground processes) under emulated links: wall "
        "time and round trips per reading, as a ratio to the ideal (readings x RTT + compute)",
    ),
}


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("bench", help="benchmarks that print figures")
    sub = p.add_subparsers(dest="bench", metavar="BENCH", required=True)
    for name, (module, help_) in BENCHES.items():
        bp = sub.add_parser(name, help=help_, description=help_)
        importlib.import_module(module).add_arguments(bp)
        bp.set_defaults(func=_runner(module))


def _runner(module: str):
    def run(args: argparse.Namespace) -> int:
        return importlib.import_module(module).run(args)

    return run
