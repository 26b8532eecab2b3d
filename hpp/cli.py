"""The `hpp` command line.

Every module in :mod:`hpp.commands` that defines ``register(subparsers)`` adds one subcommand;
``register`` must call ``parser.set_defaults(func=run)`` where ``run(args) -> int`` is the exit code.
Heavy imports belong inside ``run`` so that ``hpp --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

import hpp.commands


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hpp", description="Hybrid-Prediction integrated Planning: data, training, planning, evaluation."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(hpp.commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"hpp.commands.{info.name}")
        if hasattr(module, "register"):
            module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
