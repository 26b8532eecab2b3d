"""A user error never shows a traceback (issue 29): every `hpp <command>` given a missing path, a
file it cannot read, a wrong preset name or a checkpoint that does not fit exits 2 (bad
arguments) or 1 (bad data) with exactly one line on stderr, ``hpp <command>: ...``, naming what
is wrong.

Each case runs the real command line in a subprocess (``python -m hpp.cli``), as a user would;
every case fails before any heavy work (the CLI starts in ~0.5 s; a case that must load a
checkpoint imports torch, a few seconds), and the cases run four at a time. ``CASES`` lists, per command,
each of the four kinds of bad input the command can be given (a command without a preset or
checkpoint argument has no such case); :func:`test_every_command_is_covered` keeps it complete.
"""

from __future__ import annotations

import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
import torch
import yaml

from hpp.cli import EXIT_BAD_ARGUMENTS, EXIT_BAD_DATA, build_parser, user_error
from hpp.errors import DataError

REPO = Path(__file__).resolve().parents[2]
TINY_CHECKPOINT = REPO / "hpp" / "assets" / "hpp_tiny.pt"
PYTHON = REPO / ".venv" / "bin" / "python"

#: The kinds of bad input of issue 29 part 2 (``CASES`` adds a missing checkpoint, a checkpoint
#: whose preset is not ``--preset``'s and an unknown ablation where a command takes them).
KINDS = ("missing_path", "garbage_file", "wrong_preset", "other_preset_checkpoint")


def _run_hpp(argv: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    env.pop("HPP_DEBUG", None)
    python = PYTHON if PYTHON.exists() else Path(sys.executable)
    return subprocess.run(
        [str(python), "-m", "hpp.cli", *argv], cwd=cwd, env=env, capture_output=True, text=True, timeout=300
    )


def _assert_user_error(result: subprocess.CompletedProcess, code: int, command: str, needle: str) -> None:
    assert "Traceback" not in result.stderr, result.stderr
    assert result.returncode == code, (result.returncode, result.stderr)
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith(f"hpp {command}:"), lines
    assert needle in lines[0], (needle, lines)


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory, shared_data: Path) -> dict[str, Path]:
    """A truncated pickle, an empty file, a non-checkpoint, the tiny checkpoint relabelled as
    another preset (its weights do not fit that preset's network), a study file that is not
    YAML and one naming an unknown preset."""
    root = tmp_path_factory.mktemp("cli-errors")
    pickle_file = min((shared_data / "womd" / "scenarionet").glob("*.pkl"), key=lambda p: (p.stat().st_size, p.name))
    files = {"truncated_pickle": root / "truncated.pkl", "empty": root / "empty.pt", "not_checkpoint": root / "bad.pt"}
    files["truncated_pickle"].write_bytes(pickle_file.read_bytes()[:5000])
    files["empty"].write_bytes(b"")
    files["not_checkpoint"].write_bytes(b"\x80\x02garbage")
    checkpoint = torch.load(TINY_CHECKPOINT, map_location="cpu", weights_only=True)
    checkpoint["train_cfg"]["preset"] = checkpoint["preset"] = "womd_small"
    files["other_preset"] = root / "other_preset.pt"
    torch.save(checkpoint, files["other_preset"])
    files["tfrecord"] = sorted((shared_data / "womd" / "scenario").glob("*.tfrecord"))[0]
    files["pickle"] = pickle_file
    # A directory whose only file is unreadable: skipped (counted, logged), then nothing to train on.
    files["bad_dir"] = root / "bad_dir"
    files["bad_dir"].mkdir()
    (files["bad_dir"] / "sd_truncated.pkl").write_bytes(files["truncated_pickle"].read_bytes())
    files["bad_study"] = root / "bad_study.yaml"
    files["bad_study"].write_text("name: [unclosed\nsteps: : :\n")
    study = yaml.safe_load((REPO / "benchmarks" / "study_default.yaml").read_text())
    study["preset"] = "no_such_preset"
    files["study_wrong_preset"] = root / "wrong_preset_study.yaml"
    files["study_wrong_preset"].write_text(yaml.safe_dump(study))
    return files


BAD_ARGS, BAD_DATA = EXIT_BAD_ARGUMENTS, EXIT_BAD_DATA
OUT = ["--out", "{tmp}/out.json"]

#: (command, kind, argv after the command, exit code, what the line must name).
CASES = [
    ("demo", "missing_path", ["--scenario", "{tmp}/missing.pkl", "--out", "{tmp}/d"], BAD_ARGS, "missing.pkl"),
    ("demo", "garbage_file", ["--scenario", "{truncated_pickle}", "--out", "{tmp}/d"], BAD_DATA, "truncated.pkl"),
    (
        "demo",
        "missing_checkpoint",
        ["--scenario", "{pickle}", "--checkpoint", "{tmp}/missing.pt", "--out", "{tmp}/d"],
        BAD_ARGS,
        "missing.pt",
    ),
    (
        "demo",
        "other_preset_checkpoint",
        ["--scenario", "{pickle}", "--checkpoint", "{other_preset}", "--out", "{tmp}/d"],
        BAD_DATA,
        "other_preset.pt",
    ),
    ("eval", "missing_path", ["--data", "{tmp}/missing", *OUT], BAD_ARGS, "missing"),
    ("eval", "garbage_file", ["--data", "{truncated_pickle}", *OUT], BAD_DATA, "truncated.pkl"),
    (
        "eval",
        "wrong_preset",
        ["--baseline", "constant-velocity", "--preset", "no_such_preset", "--data", "{pickle}", *OUT],
        BAD_ARGS,
        "no_such_preset",
    ),
    (
        "eval",
        "missing_checkpoint",
        ["--checkpoint", "{tmp}/missing.pt", "--data", "{pickle}", *OUT],
        BAD_ARGS,
        "missing.pt",
    ),
    (
        "eval",
        "other_preset_checkpoint",
        ["--checkpoint", "{other_preset}", "--data", "{tfrecord}", *OUT],
        BAD_DATA,
        "other_preset.pt",
    ),
    (
        "eval",
        "checkpoint_preset_mismatch",
        ["--checkpoint", str(TINY_CHECKPOINT), "--preset", "womd_small", "--data", "{tfrecord}", *OUT],
        BAD_ARGS,
        "womd_small",
    ),
    ("export", "missing_path", ["{tmp}/missing.pt", "{tmp}/export"], BAD_ARGS, "missing.pt"),
    ("export", "garbage_file", ["{not_checkpoint}", "{tmp}/export"], BAD_DATA, "bad.pt"),
    ("export", "other_preset_checkpoint", ["{other_preset}", "{tmp}/export"], BAD_DATA, "other_preset.pt"),
    ("inspect", "missing_path", ["{tmp}/missing.pkl"], BAD_ARGS, "missing.pkl"),
    ("inspect", "garbage_file", ["{truncated_pickle}"], BAD_DATA, "truncated.pkl"),
    ("prepare", "missing_path", ["--data", "{tmp}/missing", "--out", "{tmp}/store"], BAD_ARGS, "missing"),
    ("prepare", "garbage_file", ["--data", "{truncated_pickle}", "--out", "{tmp}/store"], BAD_DATA, "truncated.pkl"),
    (
        "prepare",
        "wrong_preset",
        ["--data", "{pickle}", "--out", "{tmp}/shards", "--format", "shards", "--preset", "no_such_preset"],
        BAD_ARGS,
        "no_such_preset",
    ),
    ("render", "missing_path", ["{tmp}/missing.pkl", "--out", "{tmp}/x.png"], BAD_ARGS, "missing.pkl"),
    ("render", "garbage_file", ["{truncated_pickle}", "--out", "{tmp}/x.png"], BAD_DATA, "truncated.pkl"),
    (
        "render",
        "missing_checkpoint",
        ["{pickle}", "--checkpoint", "{tmp}/missing.pt", "--out", "{tmp}/x.png"],
        BAD_ARGS,
        "missing.pt",
    ),
    (
        "render",
        "other_preset_checkpoint",
        ["{pickle}", "--checkpoint", "{other_preset}", "--out", "{tmp}/x.png"],
        BAD_DATA,
        "other_preset.pt",
    ),
    ("render-scenario", "missing_path", ["{tmp}/missing.pkl", "--out", "{tmp}/x.png"], BAD_ARGS, "missing.pkl"),
    ("render-scenario", "garbage_file", ["{truncated_pickle}", "--out", "{tmp}/x.png"], BAD_DATA, "truncated.pkl"),
    (
        "render-scenario",
        "wrong_preset",
        ["{pickle}", "--preset", "no_such_preset", "--out", "{tmp}/x.png"],
        BAD_ARGS,
        "no_such_preset",
    ),
    ("simulate", "missing_path", ["--data", "{tmp}/missing", *OUT], BAD_ARGS, "missing"),
    (
        "simulate",
        "garbage_file",
        ["--data", "{truncated_pickle}", "--planner", "constant-velocity", *OUT],
        BAD_DATA,
        "truncated.pkl",
    ),
    (
        "simulate",
        "wrong_preset",
        ["--data", "{pickle}", "--planner", "constant-velocity", "--preset", "no_such_preset", *OUT],
        BAD_ARGS,
        "no_such_preset",
    ),
    (
        "simulate",
        "missing_checkpoint",
        ["--data", "{pickle}", "--checkpoint", "{tmp}/missing.pt", *OUT],
        BAD_ARGS,
        "missing.pt",
    ),
    (
        "simulate",
        "other_preset_checkpoint",
        ["--data", "{pickle}", "--checkpoint", "{other_preset}", *OUT],
        BAD_DATA,
        "other_preset.pt",
    ),
    (
        "simulate",
        "checkpoint_preset_mismatch",
        ["--data", "{pickle}", "--checkpoint", str(TINY_CHECKPOINT), "--preset", "womd_small", *OUT],
        BAD_ARGS,
        "womd_small",
    ),
    ("study", "missing_path", ["{tmp}/missing.yaml", "--plan"], BAD_ARGS, "missing.yaml"),
    ("study", "garbage_file", ["{bad_study}", "--plan"], BAD_ARGS, "bad_study.yaml"),
    ("study", "wrong_preset", ["{study_wrong_preset}", "--plan"], BAD_ARGS, "no_such_preset"),
    (
        "train",
        "missing_path",
        ["--preset", "tiny", "--data", "{tmp}/missing", "--out", "{tmp}/run"],
        BAD_ARGS,
        "missing",
    ),
    (
        "train",
        "garbage_file",
        ["--preset", "tiny", "--data", "{truncated_pickle}", "--out", "{tmp}/run"],
        BAD_DATA,
        "truncated.pkl",
    ),
    (
        "train",
        "wrong_preset",
        ["--preset", "no_such_preset", "--data", "{pickle}", "--out", "{tmp}/run"],
        BAD_ARGS,
        "no_such_preset",
    ),
    (
        "train",
        "wrong_ablation",
        ["--preset", "tiny", "--ablation", "T99-9", "--data", "{pickle}", "--out", "{tmp}/run"],
        BAD_ARGS,
        "T99-9",
    ),
]


def _commands() -> list[str]:
    action = next(a for a in build_parser()._actions if a.dest == "command")
    return sorted(action.choices)


def test_every_command_is_covered():
    """Every registered command has a missing-path and a garbage-file case, and a wrong-preset /
    other-preset-checkpoint case where it takes a preset / checkpoint argument."""
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    covered = {(command, kind) for command, kind, *_ in CASES}
    for command in _commands():
        dests = {a.dest for a in sub.choices[command]._actions}
        needed = {kind for kind in KINDS if kind in ("missing_path", "garbage_file")}
        needed |= {"wrong_preset"} if "preset" in dests else set()
        needed |= {"other_preset_checkpoint"} if "checkpoint" in dests else set()
        assert needed <= {kind for c, kind in covered if c == command}, (command, needed)


@pytest.fixture(scope="module")
def results(bad_files, tmp_path_factory) -> dict[tuple[str, str], subprocess.CompletedProcess]:
    """Every case's run, four subprocesses at a time (each waits mostly on its imports)."""

    def run(case):
        command, kind, argv, *_ = case
        work = tmp_path_factory.mktemp(f"{command}-{kind}")
        names = {key: str(value) for key, value in bad_files.items()} | {"tmp": str(work)}
        return (command, kind), _run_hpp([command, *(part.format(**names) for part in argv)], cwd=work)

    with ThreadPoolExecutor(max_workers=4) as pool:
        return dict(pool.map(run, CASES))


@pytest.mark.timeout(900)
@pytest.mark.parametrize(("command", "kind", "argv", "code", "needle"), CASES, ids=[f"{c}-{k}" for c, k, *_ in CASES])
def test_user_error_is_one_line_without_traceback(command, kind, argv, code, needle, results):
    _assert_user_error(results[(command, kind)], code, command, needle)


# -- the classification itself, in-process (fast) ------------------------------------------------


def test_user_error_classification():
    assert user_error(DataError("bad", path="f.pkl")) == (EXIT_BAD_DATA, "bad (file f.pkl)")
    assert user_error(FileNotFoundError(2, "No such file or directory", "/x"))[0] == EXIT_BAD_ARGUMENTS
    assert user_error(PermissionError(13, "Permission denied", "/x")) == (EXIT_BAD_ARGUMENTS, "Permission denied: /x")
    assert user_error(KeyError("unknown preset 'x'; choose one of [...]"))[0] == EXIT_BAD_ARGUMENTS
    assert user_error(ValueError("--shard must be K/N"))[0] == EXIT_BAD_ARGUMENTS
    # A KeyError or other exception that is not a name lookup is a bug: it keeps its traceback.
    assert user_error(KeyError("state")) is None
    assert user_error(ZeroDivisionError()) is None
    assert user_error(RuntimeError("CUDA out of memory")) is None
    code, message = user_error(RuntimeError("Error(s) in loading state_dict for HPP:\n\tsize mismatch"), "file c.pt")
    assert code == EXIT_BAD_DATA and "c.pt" in message and "\n" not in message


def test_train_on_a_directory_of_unreadable_files(bad_files, tmp_path):
    """Every file skipped (each one logged, naming it), then one clear error, not numpy's."""
    result = _run_hpp(
        ["train", "--preset", "tiny", "--data", str(bad_files["bad_dir"]), "--out", str(tmp_path / "run")], tmp_path
    )
    assert "Traceback" not in result.stderr, result.stderr
    assert result.returncode == BAD_DATA, (result.returncode, result.stderr)
    lines = [line for line in result.stderr.replace("\r", "\n").splitlines() if line.strip()]
    assert any("skipped" in line and "sd_truncated.pkl" in line for line in lines), lines
    assert lines[-1].startswith("hpp train: no training samples"), lines[-1]
