"""The `hpp` command line.

Every module in :mod:`hpp.commands` that defines ``register(subparsers)`` adds one subcommand;
``register`` must call ``parser.set_defaults(func=run)`` where ``run(args) -> int`` is the exit code.
Heavy imports belong inside ``run`` so that ``hpp --help`` stays fast.

A user error never shows a traceback: :func:`main` turns what a command raises for bad input
into one line ``hpp COMMAND: message`` on stderr and an exit code, 1 for bad data
(:class:`~hpp.errors.DataError`: a damaged or unusable file, a corrupt store) and 2 for bad
arguments (a missing or unreadable path, an unknown preset or ablation name, a ``ValueError``
from an argument check). ``HPP_DEBUG=1`` re-raises instead, with the traceback. Anything else is
a bug and keeps its traceback.

Before a command runs, :func:`preflight` checks the arguments most commands share, without any
heavy import: the input paths exist (``--data``, ``--scenario``, ``--checkpoint`` and the
positional scenario / checkpoint arguments) and ``--preset`` names a preset (exit 2), and when
every scenario input named is a file, that at least one of them can be read (exit 1, naming
the first bad one; otherwise commands skip unreadable inputs, counted and named). A failure is
one line within half a second instead of after torch has loaded.
"""

from __future__ import annotations

import argparse
import importlib
import os
import pickle
import pkgutil
import sys

import hpp.commands
from hpp.errors import DataError

#: Exit codes of user errors (argparse itself exits 2 for a bad command line).
EXIT_BAD_DATA = 1
EXIT_BAD_ARGUMENTS = 2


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


def _one_line(message: str) -> str:
    """``message`` on one line (YAML and Arrow errors span several)."""
    return " ".join(message.split())


def user_error(error: BaseException, checkpoint_file: str | None = None) -> tuple[int, str] | None:
    """``(exit code, message)`` when ``error`` is a user error (see the module docstring), else ``None``.

    ``checkpoint_file`` names the command's checkpoint (e.g. ``"file run/last.ckpt"``) in the
    message of one that cannot be loaded: torch's own errors do not name the file.
    """
    where = f"; {checkpoint_file}" if checkpoint_file else ""
    if isinstance(error, DataError):
        return EXIT_BAD_DATA, str(error)
    if isinstance(error, (FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError)):
        # Ours say "no such file ...: PATH"; the OS's own have strerror and filename.
        if error.filename is not None and error.strerror:
            return EXIT_BAD_ARGUMENTS, f"{error.strerror}: {error.filename}"
        return EXIT_BAD_ARGUMENTS, str(error)
    if isinstance(error, KeyError) and error.args and isinstance(error.args[0], str):
        # Name lookups (presets, ablations, refinement weights) raise KeyError("unknown ...");
        # any other KeyError is a bug.
        if error.args[0].startswith("unknown "):
            return EXIT_BAD_ARGUMENTS, error.args[0]
        return None
    if isinstance(error, ValueError):
        return EXIT_BAD_ARGUMENTS, str(error)
    if isinstance(error, (pickle.UnpicklingError, EOFError)):
        # torch.load of a file that is not a checkpoint (or an empty one).
        return (
            EXIT_BAD_DATA,
            f"not a readable checkpoint or pickle ({type(error).__name__}: {error}{where})",
        )
    if isinstance(error, RuntimeError) and str(error).startswith("Error(s) in loading state_dict"):
        # A checkpoint whose weights do not fit the network of the preset it names (another
        # preset's weights, or a damaged file): the first line names the network class.
        first_line = str(error).splitlines()[0]
        return EXIT_BAD_DATA, f"checkpoint weights do not fit its preset's network ({first_line.rstrip(':')}{where})"
    return None


#: Argument destinations that name existing inputs (``--out`` and the like are created).
INPUT_ARGUMENTS = ("data", "paths", "file", "scenario", "checkpoint")
#: Those that name scenario files or directories.
SCENARIO_ARGUMENTS = ("data", "paths", "file", "scenario")


def _paths_of(args: argparse.Namespace, names: tuple[str, ...]) -> list[tuple[str, str]]:
    out = []
    for name in names:
        value = getattr(args, name, None)
        for path in [value] if isinstance(value, str) else value if isinstance(value, list) else []:
            if isinstance(path, str):
                out.append((name, path))
    return out


def _none_readable(paths: list[str]) -> DataError | None:
    """The first file's error when every one of ``paths`` is a file and none has a readable
    first scenario (each read stops at the first scenario: one record per file at most)."""
    if not paths or not all(os.path.isfile(p) for p in paths):
        return None
    from hpp.data.readers import read_scenarios

    first = None
    for path in paths:
        try:
            next(iter(read_scenarios(path)), None)
            return None
        except DataError as error:
            first = first or error
    return first


def preflight(args: argparse.Namespace) -> tuple[int, str] | None:
    """``(exit code, message)`` for arguments that are wrong before the command starts: an input
    path that does not exist (:data:`INPUT_ARGUMENTS`), an unknown ``--preset``, or scenario
    files none of which can be read (module docstring); ``None`` when none is."""
    for name, path in _paths_of(args, INPUT_ARGUMENTS):
        if not os.path.exists(path):
            what = "checkpoint not found" if name == "checkpoint" else "no such file or directory"
            return EXIT_BAD_ARGUMENTS, f"{what}: {path}"
    preset = getattr(args, "preset", None)
    if isinstance(preset, str):
        from hpp.config import DATA_PRESETS

        if preset not in DATA_PRESETS:
            return EXIT_BAD_ARGUMENTS, f"unknown preset {preset!r}; choose one of {sorted(DATA_PRESETS)}"
    error = _none_readable([path for _, path in _paths_of(args, SCENARIO_ARGUMENTS)])
    if error is not None:
        return EXIT_BAD_DATA, str(error)
    return None


def main(argv: list[str] | None = None) -> int:
    from hpp.runtime import tune_allocator

    tune_allocator()
    args = build_parser().parse_args(argv)
    problem = preflight(args)
    if problem is not None:
        code, message = problem
        print(f"hpp {args.command}: {_one_line(message)}", file=sys.stderr)
        return code
    try:
        return int(args.func(args) or 0)
    except Exception as error:
        checkpoint_file = None
        if hasattr(args, "checkpoint"):  # commands with --checkpoint; None is the shipped default
            checkpoint_file = f"file {args.checkpoint}" if args.checkpoint else "the default checkpoint"
        handled = None if os.environ.get("HPP_DEBUG") else user_error(error, checkpoint_file)
        if handled is None:
            raise
        code, message = handled
        print(f"hpp {args.command}: {_one_line(message)}", file=sys.stderr)
        return code


if __name__ == "__main__":
    sys.exit(main())
