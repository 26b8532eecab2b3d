"""Rows, intervals, paired differences, claims, the tables and the plot of a study."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from hpp.errors import StudyError
from hpp.study.cache import write_json
from hpp.study.config import REFERENCE_BASELINE, TABLE_KEYS, StudyConfig
from hpp.study.metrics import CLOSED_LOOP_PREFIXES, PREDICTION_METRICS, MetricSpec, metric_spec


@dataclass(frozen=True)
class Row:
    """One table row: a trained run, a guidance row on a run, or the constant-velocity
    baseline. ``guidance``: the guidance of its ``refined`` plan (``None``: it has none)."""

    name: str
    kind: str  # "variant" | "guidance" | "baseline"
    paper: str
    run: str  # run id, or "constant-velocity"
    guidance: str | None
    occupancy: bool = True
    tables: tuple[str, ...] = ()
    note: str = ""


def study_rows(study: StudyConfig) -> list[Row]:
    """Every row, in display order: variants (seeds in order), guidance rows, constant velocity."""
    ref = study.reference_variant
    rows = []
    for run in study.runs():
        v = run.variant
        # Every trained row drives in closed loop (Table 7); the others are opt-in.
        tables = TABLE_KEYS if v.name == ref.name else tuple(dict.fromkeys(("table7", *v.tables)))
        rows.append(Row(run.row, "variant", v.paper, run.id, v.guidance, v.occupancy_trained, tables, v.note))
    for g in study.guidance_rows:
        base = study.base_run(g)
        rows.append(
            Row(
                g.name,
                "guidance",
                g.paper,
                base.id,
                g.guidance,
                base.variant.occupancy_trained,
                ("table7", "table11"),
                f"{g.guidance} guidance on {base.row}",
            )
        )
    rows.append(
        Row(
            REFERENCE_BASELINE,
            "baseline",
            "",
            "constant-velocity",
            None,
            True,
            TABLE_KEYS,
            "keeps the current velocity; its one plan counts as raw and refined",
        )
    )
    return rows


def resolve_row(study: StudyConfig, name: str) -> Row:
    """A row by name; a variant's name means its first seed."""
    rows = study_rows(study)
    for r in rows:
        if r.name == name:
            return r
    for run in study.runs():
        if run.variant.name == name:
            return next(r for r in rows if r.name == run.row)
    raise StudyError(f"no row {name!r}")


class StudyResults:
    """The cached evaluations of a study, as per-sample / per-scenario values by row and metric.

    ``open_loop[run_id]`` and ``closed_loop[(run_id, plan)]`` (plan: ``"raw"`` or a guidance)
    are the results of :func:`open_loop` / :func:`closed_loop`; runs not evaluated yet are
    absent and their rows print as missing.
    """

    def __init__(self, study: StudyConfig, open_loop: dict[str, dict], closed_loop: dict[tuple[str, str], dict]):
        self.study = study
        self.open_loop = open_loop
        self.closed_loop = closed_loop
        self.rows = study_rows(study)
        s = study.eval
        self._bootstrap = {"num_resamples": s.bootstrap_resamples, "confidence": s.confidence}

    def values(self, row: Row, metric: str) -> tuple[np.ndarray, list[str], list[str]] | None:
        """``(values, scenario ids, sample keys)`` of ``row`` on ``metric`` (:func:`metric_spec`),
        or ``None`` where the row has no such value (not evaluated, not measurable, occupancy
        not trained)."""
        metric_spec(metric)
        prefix, _, name = metric.partition(".")
        if prefix in CLOSED_LOOP_PREFIXES:
            plan = self._plan_of(row, CLOSED_LOOP_PREFIXES[prefix])
            res = None if plan is None else self.closed_loop.get((row.run, plan))
            if res is None or name not in res["metrics"]:
                return None
            ids = res["scenario_ids"]
            return np.asarray(res["metrics"][name], dtype=np.float64), ids, ids
        res = self.open_loop.get(row.run)
        if res is None:
            return None
        if not name:
            if prefix.startswith("occ_") and not row.occupancy:
                return None
            vals = res["prediction"].get(prefix)
        else:
            plan = self._plan_of(row, prefix)
            vals = None if plan is None else res["plans"].get(plan, {}).get(name)
        if vals is None:
            return None
        return np.asarray(vals, dtype=np.float64), res["scenario_ids"], res["samples"]

    @staticmethod
    def _plan_of(row: Row, which: str) -> str | None:
        """The plan key of a row's ``raw`` / ``refined`` plan (a baseline's one plan is both;
        a guidance row has only its refined plan)."""
        if row.kind == "baseline":
            return "raw"
        if which == "raw":
            return "raw" if row.kind == "variant" else None
        return row.guidance

    def interval(self, row: Row, metric: str) -> dict | None:
        """Mean with its scenario-bootstrap interval (:func:`scenario_bootstrap`'s dict)."""
        from hpp.metrics.bootstrap import scenario_bootstrap

        got = self.values(row, metric)
        if got is None:
            return None
        return scenario_bootstrap(got[0], got[1], **self._bootstrap)

    def difference(self, row: Row, reference: Row, metric: str) -> dict | None:
        """Paired ``row - reference`` on ``metric`` with its scenario-bootstrap interval; the
        two must have been measured on the same samples (checked)."""
        from hpp.metrics.per_sample import paired_difference

        a, b = self.values(row, metric), self.values(reference, metric)
        if a is None or b is None:
            return None
        if a[2] != b[2]:
            raise StudyError(
                f"{row.name} and {reference.name} were evaluated on different samples; "
                "delete the stale files under OUT/eval"
            )
        return paired_difference(a[0], b[0], a[1], **self._bootstrap)


# ---------------------------------------------------------------------------------------------
# Tables
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TableSpec:
    """One paper table at small scale: ``plans`` are the metric prefixes its rows appear with
    (``raw``, ``refined``, ``cl``, ``cl_raw``), ``columns`` the metric names."""

    key: str
    title: str
    plans: tuple[str, ...]
    columns: tuple[str, ...]
    note: str = ""


TABLES = {
    "table6": TableSpec(
        "table6",
        "Open-loop planning and prediction (paper Table 6, WOMD)",
        ("raw", "refined"),
        ("collision", "l2_1s", "l2_3s", "l2_5s", "min_ade", "min_fde"),
        "raw = the network plan, refined = after the hybrid-prediction refinement with the row's "
        "guidance. minADE/minFDE: marginal, every target agent, per sample.",
    ),
    "table7": TableSpec(
        "table7",
        "Closed loop, WOMD log replay (paper Table 7)",
        ("cl", "cl_raw"),
        ("success", "collision", "off_route", "progress", "pos_err_3s", "pos_err_5s", "pos_err_8s"),
        "One value per scenario; non-reactive agents replay the log.",
    ),
    "table9": TableSpec(
        "table9",
        "Modular co-design (paper Table 9; nuScenes there, WOMD here)",
        ("raw",),
        ("occ_auc", "occ_iou", "min_ade", "min_fde", "plan_ade", "collision"),
        "The network plan (no refinement), so only the network differs. Occupancy: Waymo AUC and "
        "soft IoU of the observed agents (the paper's IoU/VPQ need instance labels).",
    ),
    "table10": TableSpec(
        "table10",
        "Multi-scale prediction-wise integration (paper Table 10)",
        ("raw",),
        ("occ_auc", "occ_iou", "min_ade", "collision"),
        "As Table 9.",
    ),
    "table11": TableSpec(
        "table11",
        "Hybrid-prediction guidance (paper Table 11)",
        ("refined",),
        ("collision_1s", "collision_2s", "collision_3s", "collision", "l2_1s", "l2_2s", "l2_3s", "plan_ade"),
        "Refined plans; the reference row is row 0 (L_col + occupancy + full motion guidance), the "
        "guidance rows re-run its model with another guidance (no retraining). Collision @t s: "
        "within the first t seconds; Collision: over the whole plan.",
    ),
}


def _metric_key(prefix: str, column: str) -> str:
    return column if column in PREDICTION_METRICS else f"{prefix}.{column}"


def _fmt_interval(d: dict | None, spec: MetricSpec, signed: bool = False) -> str:
    if d is None or d.get("num_samples", 0) == 0 or not math.isfinite(d["mean"]):
        return "n/a"
    f = (lambda x: f"{x * spec.scale:+.{spec.digits}f}") if signed else (lambda x: f"{x * spec.scale:.{spec.digits}f}")
    return f"{f(d['mean'])} [{f(d['low'])}, {f(d['high'])}]"


def _row_label(row: Row, prefix: str, multi: bool) -> str:
    if not multi or row.kind == "baseline":  # the baseline has one plan, shown once
        return row.name
    if prefix in ("raw", "cl_raw"):
        return f"{row.name} · raw"
    return f"{row.name} · refined ({row.guidance})"


def _row_has(row: Row, prefix: str) -> bool:
    if row.kind == "baseline":
        return prefix != "cl_raw"  # its one plan (see build_table: shown once per table)
    if row.kind == "guidance":
        return prefix in ("refined", "cl")
    return True


def claim_verdict(diff: dict | None, spec: MetricSpec) -> str:
    """``reproduced`` / ``not reproduced`` / ``inconclusive`` for a paired difference ``row -
    reference`` that the paper says is worse (positive for a lower-is-better metric)."""
    if diff is None or diff.get("num_samples", 0) == 0 or not math.isfinite(diff["mean"]):
        return "not evaluated"
    low, high = diff["low"], diff["high"]
    worse_low, worse_high = (low, high) if spec.lower_is_better else (-high, -low)
    if worse_low > 0:
        return "reproduced"
    if worse_high < 0:
        return "not reproduced"
    return "inconclusive (interval includes zero)"


def build_table(results: StudyResults, key: str) -> dict:
    """Table ``key`` as data: rows with each metric's interval and paired difference to the
    reference, the seed spread, and the claims printed under it."""
    study = results.study
    spec = TABLES[key]
    ref = resolve_row(study, study.reference_variant.name)
    ref_runs = {run.row for run in study.runs() if run.variant.name == study.reference_variant.name}
    ref_rows = [r for r in results.rows if r.name in ref_runs]
    prefixes = [
        p for p in spec.plans if not p.startswith("cl") or CLOSED_LOOP_PREFIXES[p] in study.eval.closed_loop_plans
    ]
    multi = len(prefixes) > 1
    rows, missing = [], []
    if key == "table7" and study.eval.closed_loop_scenarios == 0:
        prefixes = []  # closed loop switched off: an empty table that says so
    for row in results.rows:
        if key not in row.tables:
            continue
        for prefix in prefixes:
            if not _row_has(row, prefix):
                continue
            if row.kind == "baseline" and prefix != prefixes[0]:
                continue  # its one plan, shown once
            metrics, diffs, present = {}, {}, False
            for column in spec.columns:
                mkey = _metric_key(prefix, column)
                metrics[column] = results.interval(row, mkey)
                present |= metrics[column] is not None
                diffs[column] = None if row == ref else results.difference(row, ref, mkey)
            label = _row_label(row, prefix, multi)
            if not present and not _evaluated(results, row, prefix):
                missing.append(label)
                continue
            rows.append(
                {
                    "row": label,
                    "name": row.name,
                    "kind": row.kind,
                    "plan": prefix,
                    "paper": row.paper,
                    "guidance": row.guidance if prefix in ("refined", "cl") else None,
                    "note": row.note,
                    "metrics": metrics,
                    "difference_to_reference": diffs,
                    "seed_spread": row.name in ref_runs and row != ref,
                }
            )
    # Measurable columns only (e.g. no L2 @5 s with a 3 s plan).
    columns = [c for c in spec.columns if any(r["metrics"][c] is not None for r in rows)] or list(spec.columns)
    for r in rows:
        r["metrics"] = {c: r["metrics"][c] for c in columns}
        r["difference_to_reference"] = {c: r["difference_to_reference"][c] for c in columns}
    claims = []
    for c in study.claims:
        if c.table != key:
            continue
        cspec = metric_spec(c.metric)
        a, b = resolve_row(study, c.row), resolve_row(study, c.reference)
        diff = results.difference(a, b, c.metric)
        spread = None
        if len(ref_rows) > 1:
            spread = results.difference(ref_rows[1], ref_rows[0], c.metric)
        verdict = claim_verdict(diff, cspec)
        within = (
            spread is not None
            and diff is not None
            and math.isfinite(diff["mean"])
            and math.isfinite(spread["mean"])
            and abs(diff["mean"]) <= abs(spread["mean"])
        )
        claims.append(
            {
                **asdict(c),
                "row_resolved": a.name,
                "reference_resolved": b.name,
                "difference": diff,
                "seed_spread": spread,
                "within_seed_spread": within,
                "verdict": verdict,
            }
        )
    note = spec.note if prefixes or key != "table7" else "Closed loop switched off (eval.closed_loop_scenarios: 0)."
    return {
        "key": key,
        "title": spec.title,
        "note": note,
        "reference": ref.name,
        "columns": columns,
        "labels": {c: metric_spec(_metric_key(prefixes[0] if prefixes else "raw", c)).label for c in columns},
        "rows": rows,
        "missing": missing,
        "claims": claims,
    }


def _evaluated(results: StudyResults, row: Row, prefix: str) -> bool:
    if prefix in CLOSED_LOOP_PREFIXES:
        plan = StudyResults._plan_of(row, CLOSED_LOOP_PREFIXES[prefix])
        return (row.run, plan) in results.closed_loop
    return row.run in results.open_loop


def format_table(table: dict, study: StudyConfig) -> str:
    """Markdown of :func:`build_table`'s dict."""
    cols = table["columns"]
    specs = {c: metric_spec(_metric_key(table["rows"][0]["plan"] if table["rows"] else "raw", c)) for c in cols}
    conf = int(round(100 * study.eval.confidence))
    ref = study.reference_variant
    lines = [
        f"### {table['title']}",
        "",
        f"Study `{study.name}`: preset `{study.preset}`, {study.steps} optimiser steps per run "
        f"(batch {study.train.get('batch_size', 8)}), seed(s) {list(study.seeds)} ({ref.name}: "
        f"{list(study.seeds_of(ref))}); reference row `{table['reference']}`. "
        f"Mean [{conf} % interval, scenario bootstrap].",
        "",
    ]
    if table["note"]:
        lines += [table["note"], ""]
    # Single-plan tables with refined plans say which guidance refined each row.
    guidance = (
        any(r["plan"] in ("refined", "cl") for r in table["rows"])
        and len({r["plan"] for r in table["rows"]} - {"cl"}) <= 1
        and table["key"] != "table6"
    )
    header = ["Row", "Paper"] + (["Guidance"] if guidance else []) + [table["labels"][c] for c in cols] + ["Samples"]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in table["rows"]:
        n = max((m["num_samples"] for m in r["metrics"].values() if m is not None), default=0)
        s = max((m["num_scenarios"] for m in r["metrics"].values() if m is not None), default=0)
        count = f"{s} scen." if r["plan"].startswith("cl") else f"{n} / {s} scen."
        lines.append(
            "| "
            + " | ".join(
                [r["row"], r["paper"] or ""]
                + ([r["guidance"] or "—"] if guidance else [])
                + [_fmt_interval(r["metrics"][c], specs[c]) for c in cols]
                + [count]
            )
            + " |"
        )
    notes = {r["name"]: r["note"] for r in table["rows"] if r["note"]}
    if notes:
        lines += [""] + [f"- *{name}*: {note}" for name, note in notes.items()]
    diff_rows = [r for r in table["rows"] if r["name"] != table["reference"]]
    if diff_rows:
        lines += [
            "",
            f"Paired difference to `{table['reference']}` (row minus reference, same samples / scenarios), "
            f"mean [{conf} % interval]; *seed spread* = the reference's other seed (training noise the "
            "interval does not cover):",
            "",
        ]
        header = ["Row"] + [f"Δ {table['labels'][c]}" for c in cols]
        lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        for r in sorted(diff_rows, key=lambda r: not r["seed_spread"]):
            label = r["row"] + (" *(seed spread)*" if r["seed_spread"] else "")
            lines.append(
                "| "
                + " | ".join(
                    [label] + [_fmt_interval(r["difference_to_reference"][c], specs[c], signed=True) for c in cols]
                )
                + " |"
            )
    if table["missing"]:
        lines += ["", "Not evaluated yet: " + ", ".join(table["missing"]) + "."]
    if table["claims"]:
        lines += ["", "Claims of the paper:", ""]
        for c in table["claims"]:
            spec = metric_spec(c["metric"])
            d = _fmt_interval(c["difference"], spec, signed=True)
            spread = (
                ""
                if c["seed_spread"] is None
                else f"; seed spread {_fmt_interval(c['seed_spread'], spec, signed=True)}"
            )
            caveat = (
                " (but no larger than the seed spread: training noise alone could give it)"
                if c["within_seed_spread"] and c["verdict"] in ("reproduced", "not reproduced")
                else ""
            )
            lines.append(
                f"- {c['statement']} ({c['paper']}): **{c['verdict']}**{caveat}. "
                f"{c['row_resolved']} − {c['reference_resolved']}, {c['metric']}: {d}{spread}."
            )
    return "\n".join(lines) + "\n"


def plot_study(
    results: StudyResults, path: Path, panels: Sequence[str] | None = None, differences: bool = False
) -> Path:
    """One PNG: a panel per metric with every row's mean and its interval (error bars); the
    full-HPP seeds side by side show the seed spread. ``differences``: each row's paired
    difference to the reference instead (a line at zero; the reference's other seed is the
    seed spread). Guidance rows are left out of the prediction panels (their predictions are
    their base run's)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = list(panels or ("raw.collision", "refined.collision", "raw.l2_3s", "min_ade", "occ_iou", "cl.success"))
    rows = results.rows
    ncols = min(3, len(panels))
    nrows = -(-len(panels) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.2 * ncols, nrows * (0.28 * len(rows) + 1.2) + 0.6), squeeze=False)
    colors = {"variant": "tab:blue", "guidance": "tab:orange", "baseline": "tab:gray"}
    ref = resolve_row(results.study, results.study.reference_variant.name)
    for ax, metric in zip(axes.flat, panels):
        spec = metric_spec(metric)
        if differences:
            ax.axvline(0.0, color="black", lw=0.8)
        for i, row in enumerate(rows):
            if row.kind == "guidance" and metric in PREDICTION_METRICS:
                continue
            d = results.difference(row, ref, metric) if differences else results.interval(row, metric)
            if d is None or not math.isfinite(d["mean"]):
                continue
            m, lo, hi = (spec.scale * d[k] for k in ("mean", "low", "high"))
            ax.errorbar([m], [i], xerr=[[m - lo], [hi - m]], fmt="o", color=colors[row.kind], capsize=3, ms=4)
        ax.set_title(f"{'Δ ' if differences else ''}{spec.label}  [{metric}]", fontsize=8)
        ax.set_yticks(np.arange(len(rows)))
        ax.set_yticklabels([r.name for r in rows], fontsize=7)
        ax.set_ylim(len(rows) - 0.5, -0.5)
        ax.grid(axis="x", alpha=0.3)
        ax.tick_params(axis="x", labelsize=7)
    for ax in list(axes.flat)[len(panels) :]:
        ax.set_visible(False)
    conf = int(round(100 * results.study.eval.confidence))
    what = f"paired difference to {ref.name}" if differences else "mean"
    fig.suptitle(
        f"Study {results.study.name} ({results.study.preset}, {results.study.steps} steps per run): "
        f"{what} and {conf} % scenario-bootstrap interval",
        fontsize=9,
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_tables(results: StudyResults, results_dir: Path) -> dict[str, str]:
    """``study_<table>.md`` and ``.json`` for every table; returns ``{table: md path}``."""
    results_dir.mkdir(parents=True, exist_ok=True)
    paths = {}
    for key in TABLE_KEYS:
        table = build_table(results, key)
        md = results_dir / f"study_{key}.md"
        md.write_text(format_table(table, results.study))
        write_json(results_dir / f"study_{key}.json", table)
        paths[key] = str(md)
    return paths
