"""`hpp study`: the paper's ablations at small scale with confidence intervals (:mod:`hpp.study`).

    hpp study benchmarks/study_v2.yaml --out runs/study_v2 [--results docs/results/study_v2]
              [--only VARIANT ...] [--data PATH ...] [--plan]

Resumable: run the same command again after a kill and it continues where it stopped.
"""

from __future__ import annotations

import argparse
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "study",
        help="ablation study: train every variant, evaluate open/closed loop, tables with 95 %% intervals",
        description="Trains each variant of the study file with the same data, step budget and seeds, evaluates "
        "each on the val split open loop and closed loop (log replay), and writes one table per "
        "paper table (study_table{6,7,9,10,11}.md + .json) and two plots: rows pooled over their seeds "
        "with scenario-bootstrap intervals, paired differences to full HPP, and the paper's claims with "
        "their seed spread and Holm-adjusted verdicts (protocol: hpp/study/__init__.py). Resumable: "
        "finished trainings and evaluations are kept; a partial training resumes.",
    )
    parser.add_argument("study", metavar="STUDY", help="study file (.yaml or .json), e.g. benchmarks/study_v2.yaml")
    parser.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="working directory: runs/ and eval/ caches (default runs/study_<name>, "
        "runs/study_<name>_smoke with a smoke option)",
    )
    parser.add_argument(
        "--results",
        default=None,
        metavar="DIR",
        help="where the tables and the plot go (default for a full study: docs/results/study for the v1 "
        "study 'default', docs/results/study_<name> for another; OUT/results with --only or a smoke option)",
    )
    parser.add_argument("--data", nargs="+", default=None, metavar="PATH", help="replace the study's data paths")
    parser.add_argument(
        "--only",
        nargs="+",
        default=None,
        metavar="VARIANT",
        help="train and evaluate only these variants now (a later run without --only does the rest)",
    )
    parser.add_argument("--plan", action="store_true", help="print the runs, the budget and their state; do nothing")
    smoke = parser.add_argument_group(
        "smoke runs",
        "replace the study's budget or evaluation size (e.g. to check a study file end to end in "
        "minutes); with any of them the tables go to OUT/results unless --results is given",
    )
    smoke.add_argument(
        "--steps",
        type=int,
        default=None,
        help="optimiser steps per run (checkpoint only at the end if the study's interval does not divide it)",
    )
    smoke.add_argument("--max-eval-samples", type=int, default=None, help="open-loop val samples")
    smoke.add_argument("--closed-loop-scenarios", type=int, default=None, help="closed-loop val scenarios")
    smoke.add_argument("--closed-loop-max-steps", type=int, default=None, help="simulated steps per scenario")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    from hpp.distributed import add_ray_arguments

    add_ray_arguments(parser, "training run (variant x seed), then one per evaluation")
    parser.set_defaults(func=run)


#: Options that shrink a study (argument name -> where it goes in the study).
SMOKE_OPTIONS = {
    "steps": None,
    "max_eval_samples": "eval",
    "closed_loop_scenarios": "eval",
    "closed_loop_max_steps": "eval",
}


def with_smoke_options(study, args: argparse.Namespace):
    """The study with the smoke options that were given (checked again)."""
    from dataclasses import replace

    from hpp.study import validate_study

    top = {k: getattr(args, k) for k, where in SMOKE_OPTIONS.items() if where is None and getattr(args, k) is not None}
    ev = {k: getattr(args, k) for k, where in SMOKE_OPTIONS.items() if where == "eval" and getattr(args, k) is not None}
    if not top and not ev:
        return study
    train = dict(study.train)
    if "steps" in top and top["steps"] % int(train.get("checkpoint_every_n_steps", 50)):
        train["checkpoint_every_n_steps"] = top["steps"]  # the last step must write the checkpoint
    study = replace(study, **top, train=train, eval=replace(study.eval, **ev))
    validate_study(study)
    return study


def run(args: argparse.Namespace) -> int:
    import contextlib
    from pathlib import Path

    from hpp.distributed import Cluster, options_from_args
    from hpp.study import StudyError, load_study, plan_text, run_study

    ray_options = options_from_args(args, progress=not args.no_progress)

    try:
        study = with_smoke_options(load_study(args.study), args)
    except StudyError as error:
        print(f"hpp study: {error}", file=sys.stderr)
        return 2
    smoke = any(getattr(args, name) is not None for name in SMOKE_OPTIONS)
    # A smoke run gets its own directory: the full study's runs have another configuration.
    out = Path(args.out or f"runs/study_{study.name}{'_smoke' if smoke else ''}")
    # v1's tables are docs/results/study; another study never writes over them.
    full = "docs/results/study" if study.name == "default" else f"docs/results/study_{study.name}"
    results = args.results or (out / "results" if smoke or args.only else full)
    if args.plan:
        print(plan_text(study, out))
        return 0
    import torch

    torch.set_num_threads(max(1, args.threads))
    print(plan_text(study, out), file=sys.stderr)
    try:
        with Cluster(ray_options) if ray_options is not None else contextlib.nullcontext() as cluster:
            log = run_study(
                study,
                out,
                results,
                data=args.data,
                only=args.only,
                progress=not args.no_progress,
                mapper=None if cluster is None else cluster.map,
                threads=args.threads,
            )
    except (StudyError, FileNotFoundError) as error:
        print(f"hpp study: {error}", file=sys.stderr)
        return 2
    for path in log["tables"].values():
        print(Path(path).read_text())
    print(
        f"hpp study: trained {len(log['trained'])}, resumed {len(log['resumed'])}, kept {len(log['train_cached'])} "
        f"runs; evaluated {len(log['evaluated'])}, kept {len(log['eval_cached'])} evaluations; tables in "
        f"{Path(log['tables']['table6']).parent}, plots {log['plot']} and {log['plot_differences']}",
        file=sys.stderr,
    )
    if log.get("failed"):  # --ray: tasks that raised a DataError or were lost after their retries
        print(
            f"hpp study: {len(log['failed'])} task(s) failed and are left out of the tables, e.g. "
            f"{log['failed'][0]['task']}: {log['failed'][0]['reason']}",
            file=sys.stderr,
        )
        return 1
    return 0
