"""The paper's ablations (Tables 6, 7, 9, 10, 11) at small scale, with confidence intervals.

One study file (YAML or JSON, :func:`load_study`; ``benchmarks/study_v2.yaml``) lists the
variants; :func:`run_study` trains each of them with the same data, the same number of
optimiser steps and the same seeds, evaluates every trained run on the val split open loop and
closed loop, and writes one table per paper table (``study_table{6,7,9,10,11}.md`` + ``.json``)
and plots with error bars (``study.png``: every value with each seed's mean beside it;
``study_differences.png``: every paired difference to full HPP). ``hpp study`` is its command line.

Protocol v2 (issue 31; documented here because it decides the numbers; v1 differed in the four
points marked *v2*):

* **Training** (:func:`hpp.train.train`): ``TrainConfig(preset, seed, ablation,
  model_overrides, loss, **study.train)`` with ``max_steps = steps`` for every run; the epoch
  count is set to ``steps`` so that the step budget, not the epoch count, ends each run (the
  cosine schedule spans exactly ``steps``), and early stopping is off (same budget for all).
  The data go through the scenario store as ``hpp train`` reads them (raw files are written
  into a cached store once). The weights evaluated are those after the last step
  (``last.ckpt``), not the lowest validation loss: the validation split is the evaluation split
  here, and choosing a checkpoint on it would favour variants by their noise.
* **Seeds** (*v2*): every variant is trained with every seed of the study (``seeds``; >= 3 in
  ``benchmarks/study_v2.yaml``), one run each; a guidance row re-runs every seed of its
  variant. A table row is a variant or guidance row *pooled over its seeds* (rows of v1 were
  runs).
* **One change per row** (*v2*, :mod:`hpp.study.changes`): every row names the one thing it
  changes (``changes``, a :data:`~hpp.study.changes.CHANGES` entry) and the row it changes it
  from (``against``, default full HPP); the study file is refused unless the two rows' effective
  settings (network, loss, refinement) differ in exactly that change's settings
  (``require_one_change``). Table 6's baselines (Vanilla IL, GameFormer-style) are other
  methods and are the documented exceptions.
* **Open loop**: the val split (:class:`~hpp.data.dataset.ScenarioDataset` ``split="val"``,
  recorded ego, the preset's sample stride); with ``max_eval_samples`` an evenly spaced subset
  of it, so the samples still come from as many scenarios as possible. One network pass per
  batch gives the raw network plan, each needed refinement guidance's refined plan
  (:func:`hpp.refine.refine_batch`) and the prediction metrics; every outcome is kept per
  sample (:mod:`hpp.metrics.per_sample`). Collisions are ``planning.collision_rate``'s check
  (circle model, the plan's own box heading) over the full planning horizon (``collision``),
  and within 1 / 2 / 3 s; Table 11 (*v2*) is judged on the full horizon. A variant without
  refinement (``guidance: null``: Vanilla IL) has only its raw plan; one without a trained
  output (a zero loss weight) has no metrics for it (``n/a``).
* **Closed loop**: WOMD log replay (:func:`hpp.sim.log_replay.simulate_log_replay`, the
  paper's 2 Hz replanning) of the val scenarios, one value per scenario, the refined plan of
  each row (``closed_loop_plans`` can add the raw one; a variant without refinement drives its
  raw plan).
* **Intervals** (:mod:`hpp.study.stats`): a row's value is the mean over samples of the
  per-sample mean over its seeds, with a 95 % scenario-bootstrap interval (samples of one
  scenario are not independent, so whole scenarios are resampled); a paired difference pairs
  seed s of the row with seed s of the reference on the same samples, averages the per-seed
  differences per sample and bootstraps those over scenarios. The interval covers the choice
  of scenarios only; the *seed spread* of an effect (*v2*) is the range of its per-seed
  differences (each over all samples).
* **Claims** (*v2*): each study file lists the paper's claims (which row should be worse than
  which on which metric, with the paper's table and rows). Each gets a two-sided bootstrap
  p-value of a zero effect; the p-values of all the study's claims are Holm-Bonferroni
  adjusted (family-wise alpha = 1 - ``eval.confidence``). A claim is *reproduced* when the
  interval excludes zero in the paper's direction, the Holm-adjusted p < alpha and the seed
  spread is smaller than the effect; *not reproduced* when the same holds the other way;
  *inconclusive* otherwise, the line saying which condition failed. Each claim line states the
  paper's direction, our effect with its interval, the seeds and per-seed effects, p and the
  Holm-adjusted p.
* **Constant velocity** (:func:`hpp.inference.constant_velocity`,
  :class:`~hpp.sim.planners.ConstantVelocityPlanner`) is evaluated on the same samples and
  scenarios and shown in the open- and closed-loop tables.
* **Resumable**: one run directory per (variant, seed) under ``OUT/runs``; a finished
  training (``trained.json``) is never redone, a partial one (``checkpoints/last.ckpt`` before
  the budget) continues with ``resume=True``; each finished evaluation is a JSON file under
  ``OUT/eval`` keyed by what it depends on (checkpoint hash, samples, settings) and is not
  recomputed while the key matches. A run directory made with another training configuration
  is an error, never silently reused. A resumed run is the uninterrupted run exactly, dropout
  included: the checkpoint carries the random state and the loaders' generators (the test kills
  a run mid-training and checks the tables are identical). Tables show what exists: a row pools
  the seeds evaluated so far and lists them.

Variants of the v2 study (``benchmarks/study_v2.yaml``; v1: ``benchmarks/study_default.yaml``):

* **GameFormer-style** (Table 6's GameFormer: prediction-integrated planning without
  occupancy, a baseline): MS-OccFormer's output is used nowhere and not trained:
  ``gt_mode2occ=False, planner_occ=False`` (no Mode2Occ in GTFormer's levels or in the Ego
  Planner, the only readers of H_occ), ``LossConfig.occupancy_weight = mask_weight = 0``,
  refinement guidance ``modes``. There is no switch that removes the module itself: it still
  runs (its compute is spent) and its untrained output is not scored (occupancy metrics
  ``n/a``).
* **Vanilla IL** (Table 6 / 7, a baseline): a plain imitation planner
  (``ModelConfig.planner_imitation``: the scene encoder's ego token and the plan context, no
  GTFormer ego query, no interaction or occupancy attention), trained by the plan's imitation
  loss alone (L_IL, L_col, L_occ and the mask loss at 0: its prediction and occupancy metrics
  are ``n/a``), scored and driven on its raw plan (no refinement); its closed-loop claims
  compare it with HPP's raw plan.
* **T9-3**: the paper's row 3 only (``occ_motion_fusion``, ``occ_agent_conditioned`` off; our
  priors on). **Occupancy priors**: our three priors off (``ablation: no-priors``; v1's T9-3
  turned them off with the paper's switches). T9-6, T9-9 and Table 10's "w/o attention mask"
  are their :data:`hpp.model.config.ABLATIONS` rows. **No L_col** (Table 11 row 1) is
  ``collision_weight = 0`` refined without guidance, its one change against Table 11 row 2
  (full HPP refined without guidance); Table 11's other rows (2-6, row 6 = occupancy +
  most-likely, ``occupancy_most_likely``) are guidance rows on full HPP (no retraining).

Modules by role: :mod:`~hpp.study.config` (the study file), :mod:`~hpp.study.metrics` (metric
keys and directions), :mod:`~hpp.study.training`, :mod:`~hpp.study.evaluation`,
:mod:`~hpp.study.tables` (rows, intervals, claims, tables, plot), :mod:`~hpp.study.stats`
(pooling, seed spread, Holm, verdicts), :mod:`~hpp.study.changes` (one change per row),
:mod:`~hpp.study.cache`; this module runs them in order.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from hpp.errors import StudyError
from hpp.study.cache import cached, read_cached, write_json
from hpp.study.config import (
    Claim,
    EvalSettings,
    GuidanceRow,
    Run,
    StudyConfig,
    Variant,
    load_study,
    study_from_dict,
    validate_study,
)
from hpp.study.evaluation import EvalData, closed_loop, cv_open_loop, cv_planner, hpp_planner, open_loop
from hpp.study.tables import StudyResults, build_table, plot_study, resolve_row, study_rows, write_tables
from hpp.study.training import ensure_trained, read_marker

__all__ = [
    "Claim",
    "EvalSettings",
    "GuidanceRow",
    "Run",
    "StudyConfig",
    "StudyError",
    "StudyResults",
    "Variant",
    "build_table",
    "eval_jobs",
    "load_results",
    "load_study",
    "plan_text",
    "resolve_row",
    "run_study",
    "study_from_dict",
    "study_rows",
    "validate_study",
]


@dataclass
class EvalJob:
    """One cached evaluation: open loop of a run (``plan`` None) or closed loop of a run's
    ``plan`` (``"raw"`` or a guidance); ``run`` is a run id or ``"constant-velocity"``."""

    label: str
    run: str
    plan: str | None
    path: Path
    key: dict
    compute: Callable[[], dict]


def eval_jobs(study: StudyConfig, out: Path, eval_data: EvalData, progress: bool = True) -> list[EvalJob]:
    """Every evaluation the study's tables need, for the runs trained so far."""
    jobs = []
    plans_cl = study.eval.closed_loop_plans
    closed = study.eval.closed_loop_scenarios != 0
    for run in study.runs():
        marker = read_marker(out, run)
        if marker is None:
            continue  # not trained yet: a later invocation trains and evaluates it
        jobs += _run_jobs(study, out, run, marker["model_sha256"], eval_data, closed, plans_cl, progress)
    jobs.append(
        EvalJob(
            "constant-velocity:open_loop",
            "constant-velocity",
            None,
            out / "eval" / "constant-velocity.open_loop.json",
            {"kind": "open_loop", "run": "constant-velocity", **eval_data.open_loop_key()},
            lambda: cv_open_loop(study, eval_data, progress),
        )
    )
    if closed:
        jobs.append(
            EvalJob(
                "constant-velocity:closed_loop:raw",
                "constant-velocity",
                "raw",
                out / "eval" / "constant-velocity.closed_loop.json",
                {"kind": "closed_loop", "run": "constant-velocity", **eval_data.closed_loop_key()},
                lambda: closed_loop(
                    cv_planner(eval_data.data_cfg),
                    eval_data.scenarios(),
                    eval_data,
                    "closed loop constant velocity",
                    progress=progress,
                ),
            )
        )
    return jobs


def _run_jobs(study, out, run, model_sha, eval_data, closed, plans_cl, progress) -> list[EvalJob]:
    loaded: list = []

    def model():
        if not loaded:  # loaded once per run, and only if one of its evaluations is not cached
            from hpp.inference import load_checkpoint

            loaded.extend(load_checkpoint(out / "runs" / run.id / "model.pt"))
        return loaded

    guidances = study.guidances_of(run)
    jobs = [
        EvalJob(
            f"{run.id}:open_loop",
            run.id,
            None,
            out / "eval" / f"{run.id}.open_loop.json",
            {
                "kind": "open_loop",
                "run": run.id,
                "model_sha256": model_sha,
                "guidances": guidances,
                **eval_data.open_loop_key(),
            },
            lambda: open_loop(
                *model(),
                eval_data.samples(),
                guidances,
                study.eval.batch_size,
                f"open loop {run.row}",
                occupancy=run.variant.occupancy_trained,
                progress=progress,
            ),
        )
    ]
    if closed:
        # A variant without refinement drives its raw plan (its only one) whatever the settings say.
        raw = "raw" in plans_cl or run.variant.guidance is None
        plans = (["raw"] if raw else []) + (guidances if "refined" in plans_cl else [])
        for plan in plans:
            jobs.append(
                EvalJob(
                    f"{run.id}:closed_loop:{plan}",
                    run.id,
                    plan,
                    out / "eval" / f"{run.id}.closed_loop.{plan}.json",
                    {
                        "kind": "closed_loop",
                        "run": run.id,
                        "plan": plan,
                        "model_sha256": model_sha,
                        **eval_data.closed_loop_key(),
                    },
                    lambda plan=plan: closed_loop(
                        hpp_planner(*model(), plan),
                        eval_data.scenarios(),
                        eval_data,
                        f"closed loop {run.row} [{plan}]",
                        progress=progress,
                    ),
                )
            )
    return jobs


def _results_of(study: StudyConfig, jobs: Sequence[EvalJob], found: dict[str, dict]) -> StudyResults:
    open_results = {j.run: found[j.label] for j in jobs if j.plan is None and j.label in found}
    closed_results = {(j.run, j.plan): found[j.label] for j in jobs if j.plan is not None and j.label in found}
    return StudyResults(study, open_results, closed_results)


def load_results(study: StudyConfig, out: str | os.PathLike, data: Sequence[str] | None = None) -> StudyResults:
    """The study's evaluations that are on disk and still match it (nothing is computed)."""
    out = Path(out)
    eval_data = EvalData(study, [str(p) for p in (data or study.data)])
    jobs = eval_jobs(study, out, eval_data, progress=False)
    found = {}
    for job in jobs:
        result = read_cached(job.path, job.key)
        if result is not None:
            found[job.label] = result
    return _results_of(study, jobs, found)


def run_study(
    study: StudyConfig,
    out: str | os.PathLike,
    results_dir: str | os.PathLike | None = None,
    data: Sequence[str] | None = None,
    only: Sequence[str] | None = None,
    progress: bool = True,
    mapper: Callable[..., Any] | None = None,
    threads: int = 1,
) -> dict:
    """Train, evaluate and tabulate (see the module docstring); returns what this invocation
    did: ``{"trained", "resumed", "train_cached", "evaluated", "eval_cached": [labels],
    "tables": {key: md path}, "plot", "plot_differences": paths}`` (also written to
    ``OUT/invocation.json``).

    Args:
        out: the study's working directory (``runs/``, ``eval/``).
        results_dir: where the tables and the plot go (default ``OUT/results``).
        data: replaces the study's data paths.
        only: variant names to train and evaluate now; the others are left as they are (a
            later invocation without ``only`` does the rest) and the tables hold what exists.
        mapper: runs the trainings (one per variant x seed) and then the evaluations elsewhere,
            side by side (``hpp study --ray``: :meth:`hpp.distributed.Cluster.map`, called as
            ``mapper(fn, items, shared=..., labels=..., desc=..., unit=..., num_cpus=threads)``, yielding
            outcomes with ``ok``, ``value``, ``failure`` in the items' order); each task writes
            the same files as the loop here (run directories, ``OUT/eval`` caches), so the
            tables are the same. A run whose task failed is listed under ``failed`` and left
            out of the tables; ``threads``: torch threads of each task.
    """
    out = Path(out)
    results_dir = Path(results_dir) if results_dir is not None else out / "results"
    data = [str(p) for p in (data or study.data)]
    runs = study.runs()
    selected = runs
    if only:
        names = {r.variant.name for r in runs} | {r.row for r in runs}
        unknown = sorted(set(only) - names)
        if unknown:
            raise StudyError(f"--only: no variant {unknown}; the study has {sorted({r.variant.name for r in runs})}")
        selected = [r for r in runs if r.variant.name in only or r.row in only]
    log: dict[str, Any] = {"trained": [], "resumed": [], "train_cached": [], "evaluated": [], "eval_cached": []}
    status_key = {"cached": "train_cached", "resumed": "resumed", "trained": "trained"}
    if mapper is None:
        for run in selected:
            status = ensure_trained(study, run, data, out, progress=progress)
            log[status_key[status]].append(run.id)
    else:
        log["failed"] = []
        shared = (study, data, str(out), threads)
        labels = [run.id for run in selected]
        train_tasks = mapper(
            _train_task, selected, shared=shared, labels=labels, desc="study train", unit="run", num_cpus=threads
        )
        for outcome in train_tasks:
            if outcome.ok:
                log[status_key[outcome.value]].append(outcome.label)
            else:
                log["failed"].append({"task": outcome.label, "reason": outcome.failure.message})

    eval_data = EvalData(study, data)
    jobs = eval_jobs(study, out, eval_data, progress)
    wanted = {r.id for r in selected} | {"constant-velocity"}
    computed_elsewhere: set[str] = set()
    if mapper is not None:
        todo = [job.label for job in jobs if job.run in wanted and read_cached(job.path, job.key) is None]
        shared = (study, data, str(out), threads)
        eval_tasks = mapper(
            _eval_task, todo, shared=shared, labels=todo, desc="study eval", unit="evaluation", num_cpus=threads
        )
        for outcome in eval_tasks:
            if outcome.ok:
                computed_elsewhere.add(outcome.label)
            else:
                log["failed"].append({"task": outcome.label, "reason": outcome.failure.message})
    failed = {f["task"] for f in log.get("failed", [])}
    found = {}
    for job in jobs:
        if job.run in wanted and job.label not in failed and job.run not in failed:
            found[job.label], computed = cached(job.path, job.key, job.compute)
            log["evaluated" if computed or job.label in computed_elsewhere else "eval_cached"].append(job.label)
        else:  # not selected now: shown if an earlier invocation evaluated it
            result = read_cached(job.path, job.key)
            if result is not None:
                found[job.label] = result
    results = _results_of(study, jobs, found)
    log["tables"] = write_tables(results, results_dir)
    log["plot"] = str(plot_study(results, results_dir / "study.png"))
    log["plot_differences"] = str(plot_study(results, results_dir / "study_differences.png", differences=True))
    write_json(out / "invocation.json", log)
    return log


def _train_task(run: Run, study: StudyConfig, data: list[str], out: str, threads: int) -> str:
    """``hpp study --ray``: one run's training (a Ray task; resumes a partial run, as here)."""
    import torch

    torch.set_num_threads(max(1, threads))
    return ensure_trained(study, run, data, Path(out), progress=False)


def _eval_task(label: str, study: StudyConfig, data: list[str], out: str, threads: int) -> bool:
    """``hpp study --ray``: one evaluation (a Ray task), written to its ``OUT/eval`` cache file
    exactly as :func:`run_study` writes it; returns whether it was computed."""
    import torch

    torch.set_num_threads(max(1, threads))
    (job,) = [job for job in eval_jobs(study, Path(out), EvalData(study, data), progress=False) if job.label == label]
    return cached(job.path, job.key, job.compute)[1]


def plan_text(study: StudyConfig, out: Path | None = None) -> str:
    """What the study will do (``hpp study --plan``): its runs, budget and rows."""
    batch = int(study.train.get("batch_size", 8))
    lines = [
        f"study {study.name!r}: preset {study.preset}, {study.steps} steps per run "
        f"({study.steps * batch:,} samples seen at batch {batch}), {len(study.runs())} runs = "
        f"{study.total_steps()} optimiser steps in all"
    ]
    if study.budget_note:
        lines.append(f"  budget: {study.budget_note}")
    for run in study.runs():
        state = ""
        if out is not None:
            d = out / "runs" / run.id
            state = (
                " [trained]"
                if (d / "trained.json").exists()
                else " [partial]"
                if (d / "checkpoints" / "last.ckpt").exists()
                else ""
            )
        v = run.variant
        change = f"; changes {v.changes} against {v.against or study.reference_variant.name}" if v.changes else ""
        guidance = f"guidance {v.guidance}" if v.guidance is not None else "no refinement (raw plan only)"
        lines.append(
            f"  run {run.id}: {run.row} ({v.paper or 'full HPP'}; ablation {v.ablation}, overrides "
            f"{dict(v.model_overrides)}, loss {dict(v.loss)}, {guidance}{change}){state}"
        )
    for g in study.guidance_rows:
        change = f"; changes {g.changes} against {g.against or study.reference_variant.name}" if g.changes else ""
        lines.append(f"  guidance row {g.name}: {g.guidance} on every seed of {study.base_variant(g).name}{change}")
    s = study.eval
    lines.append(
        f"  eval: {s.max_eval_samples or 'all'} val samples, "
        f"{s.closed_loop_scenarios if s.closed_loop_scenarios is not None else 'all'} "
        f"closed-loop scenarios at {s.replan_hz:g} Hz ({', '.join(s.closed_loop_plans)} plans), "
        f"{len(study.claims)} claims (Holm-Bonferroni over all of them, family-wise alpha "
        f"{1 - s.confidence:.2g}, {s.bootstrap_resamples} bootstrap resamples)"
    )
    return "\n".join(lines)
