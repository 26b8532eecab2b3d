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
from hpp.study.stats import holm, pooled_bootstrap, verdict


@dataclass(frozen=True)
class Row:
    """One table row: a trained variant (pooled over its seeds), a guidance row on a variant's
    runs, or the constant-velocity baseline. ``runs``: ``(seed, run id)`` per seed (the
    baseline: ``((None, "constant-velocity"),)``); ``guidance``: the guidance of its
    ``refined`` plan (``None``: it has none, only the raw plan); ``change``: what it changes
    (:data:`hpp.study.changes.CHANGES`' description), ``against``: the row it changes it from."""

    name: str
    kind: str  # "variant" | "guidance" | "baseline"
    paper: str
    runs: tuple[tuple[int | None, str], ...]
    guidance: str | None
    occupancy: bool = True
    motion: bool = True
    tables: tuple[str, ...] = ()
    note: str = ""
    change: str = ""
    against: str = ""

    @property
    def seeds(self) -> list[int]:
        return [s for s, _ in self.runs if s is not None]


def study_rows(study: StudyConfig) -> list[Row]:
    """Every row, in display order: variants, guidance rows, constant velocity."""
    from hpp.study.changes import CHANGES

    ref = study.reference_variant

    def change_of(item) -> tuple[str, str]:
        if not item.changes:
            return ("", "")
        return (CHANGES[item.changes].description, item.against or ref.name)

    rows = []
    for v in study.variants:
        runs = tuple((r.seed, r.id) for r in study.runs_of(v.name))
        # Every trained row drives in closed loop (Table 7); the others are opt-in.
        tables = TABLE_KEYS if v.name == ref.name else tuple(dict.fromkeys(("table7", *v.tables)))
        change, against = change_of(v)
        rows.append(
            Row(
                v.name,
                "variant",
                v.paper,
                runs,
                v.guidance,
                v.occupancy_trained,
                v.motion_trained,
                tables,
                v.note,
                change,
                against,
            )
        )
    for g in study.guidance_rows:
        base = study.base_variant(g)
        change, against = change_of(g)
        rows.append(
            Row(
                g.name,
                "guidance",
                g.paper,
                tuple((r.seed, r.id) for r in study.runs_of(base.name)),
                g.guidance,
                base.occupancy_trained,
                base.motion_trained,
                ("table7", "table11"),
                f"{g.guidance} guidance on {base.name}'s models",
                change,
                against,
            )
        )
    rows.append(
        Row(
            REFERENCE_BASELINE,
            "baseline",
            "",
            ((None, "constant-velocity"),),
            None,
            True,
            True,
            TABLE_KEYS,
            "keeps the current velocity; its one plan counts as raw and refined",
        )
    )
    return rows


def resolve_row(study: StudyConfig, name: str) -> Row:
    """A row by name."""
    for r in study_rows(study):
        if r.name == name:
            return r
    raise StudyError(f"no row {name!r}")


class StudyResults:
    """The cached evaluations of a study, as per-seed, per-sample / per-scenario values by row
    and metric.

    ``open_loop[run_id]`` and ``closed_loop[(run_id, plan)]`` (plan: ``"raw"`` or a guidance)
    are the results of :func:`open_loop` / :func:`closed_loop`; runs not evaluated yet are
    absent: a row pools the seeds evaluated so far, and prints as missing without any.
    """

    def __init__(self, study: StudyConfig, open_loop: dict[str, dict], closed_loop: dict[tuple[str, str], dict]):
        self.study = study
        self.open_loop = open_loop
        self.closed_loop = closed_loop
        self.rows = study_rows(study)
        s = study.eval
        self._bootstrap = {"num_resamples": s.bootstrap_resamples, "confidence": s.confidence}
        self._claims: list[dict] | None = None

    def values(self, row: Row, metric: str) -> tuple[dict, list[str], list[str]] | None:
        """``({seed: values}, scenario ids, sample keys)`` of ``row`` on ``metric``
        (:func:`metric_spec`; the baseline's one "seed" is ``None``), over the seeds evaluated
        so far, or ``None`` where the row has no such value (not evaluated, not measurable, the
        output not trained). Every seed must have been evaluated on the same samples."""
        metric_spec(metric)
        per_seed, keys, ids = {}, None, None
        for seed, run in row.runs:
            got = self._run_values(row, run, metric)
            if got is None:
                continue
            if keys is not None and got[2] != keys:
                raise StudyError(
                    f"the seeds of {row.name} were evaluated on different samples; "
                    "delete the stale files under OUT/eval"
                )
            per_seed[seed], ids, keys = got
        if not per_seed:
            return None
        return per_seed, ids, keys

    def _run_values(self, row: Row, run: str, metric: str) -> tuple[np.ndarray, list[str], list[str]] | None:
        prefix, _, name = metric.partition(".")
        if prefix in CLOSED_LOOP_PREFIXES:
            plan = self._plan_of(row, CLOSED_LOOP_PREFIXES[prefix])
            res = None if plan is None else self.closed_loop.get((run, plan))
            if res is None or name not in res["metrics"]:
                return None
            ids = res["scenario_ids"]
            return np.asarray(res["metrics"][name], dtype=np.float64), ids, ids
        res = self.open_loop.get(run)
        if res is None:
            return None
        if not name:
            if prefix.startswith("occ_") and not row.occupancy:
                return None
            if prefix in ("min_ade", "min_fde") and not row.motion:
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
        a guidance row has only its refined plan, a variant without refinement only its raw
        one)."""
        if row.kind == "baseline":
            return "raw"
        if which == "raw":
            return "raw" if row.kind == "variant" else None
        return row.guidance

    def interval(self, row: Row, metric: str) -> dict | None:
        """Seed-pooled mean with its scenario-bootstrap interval and the per-seed means
        (:func:`hpp.study.stats.pooled_bootstrap`'s dict)."""
        got = self.values(row, metric)
        if got is None:
            return None
        per_seed, ids, _ = got
        return {**pooled_bootstrap(np.stack(list(per_seed.values())), ids, **self._bootstrap), "seeds": list(per_seed)}

    def difference(self, row: Row, reference: Row, metric: str) -> dict | None:
        """Paired ``row - reference`` on ``metric``, seed ``s`` of the row with seed ``s`` of the
        reference (a seedless baseline pairs with every seed), pooled over the common seeds,
        with its scenario-bootstrap interval, p-value and seed spread
        (:func:`hpp.study.stats.pooled_bootstrap`); the two must have been measured on the same
        samples (checked)."""
        a, b = self.values(row, metric), self.values(reference, metric)
        if a is None or b is None:
            return None
        if a[2] != b[2]:
            raise StudyError(
                f"{row.name} and {reference.name} were evaluated on different samples; "
                "delete the stale files under OUT/eval"
            )
        sa, sb = a[0], b[0]
        if None in sa or None in sb:
            pairs = [(s, s2) for s in sa for s2 in sb]
        else:
            pairs = [(s, s) for s in sa if s in sb]
        if not pairs:
            return None
        diffs = np.stack([sa[x] - sb[y] for x, y in pairs])
        seeds = [x if x is not None else y for x, y in pairs]
        return {**pooled_bootstrap(diffs, a[1], **self._bootstrap), "seeds": seeds}

    def claims(self) -> list[dict]:
        """Every claim of the study with its pooled effect, seed spread, p-value, Holm-adjusted
        p-value (over all the study's claims) and verdict (:mod:`hpp.study.stats`)."""
        if self._claims is None:
            study = self.study
            alpha = 1.0 - study.eval.confidence
            found = []
            for c in study.claims:
                a, b = resolve_row(study, c.row), resolve_row(study, c.reference)
                found.append((c, a, b, self.difference(a, b, c.metric)))
            p_values = [math.nan if d is None else d["p_value"] for _, _, _, d in found]
            adjusted = holm(p_values)
            out = []
            for (c, a, b, diff), p_adj in zip(found, adjusted):
                spec = metric_spec(c.metric)
                out.append(
                    {
                        **asdict(c),
                        "row_resolved": a.name,
                        "reference_resolved": b.name,
                        "paper_direction": _direction(a.name, b.name, spec),
                        "difference": diff,
                        "p_value": None if diff is None else diff["p_value"],
                        "p_holm": p_adj,
                        "num_claims": len(found),
                        "alpha": alpha,
                        "verdict": verdict(diff, spec.lower_is_better, p_adj, alpha),
                    }
                )
            self._claims = out
        return self._claims


def _direction(row: str, reference: str, spec: MetricSpec) -> str:
    worse, sign = ("higher", ">") if spec.lower_is_better else ("lower", "<")
    return f"{row} worse than {reference}: {worse} {spec.label} (row − reference {sign} 0)"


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
        (
            "collision_1s",
            "collision_2s",
            "collision_3s",
            "collision",
            "l2_1s",
            "l2_2s",
            "l2_3s",
            "l2_5s",
            "plan_ade",
        ),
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


def _row_has(row: Row, prefix: str, closed_loop_plans: Sequence[str]) -> bool:
    if row.kind == "baseline":
        return prefix != "cl_raw"  # its one plan (see build_table: shown once per table)
    if row.kind == "guidance":
        return prefix in ("refined", "cl")
    if row.guidance is None:  # no refinement: its raw plan is its only plan
        return prefix in ("raw", "cl_raw")
    return prefix != "cl_raw" or "raw" in closed_loop_plans


def _table_prefixes(study: StudyConfig, spec: TableSpec) -> list[str]:
    """The plans a table shows: closed-loop ones only where they are driven (the raw plan of a
    variant without refinement always is)."""
    unrefined = any(v.guidance is None for v in study.variants)
    out = []
    for p in spec.plans:
        if p in CLOSED_LOOP_PREFIXES:
            plan = CLOSED_LOOP_PREFIXES[p]
            if plan not in study.eval.closed_loop_plans and not (plan == "raw" and unrefined):
                continue
        out.append(p)
    return out


def build_table(results: StudyResults, key: str) -> dict:
    """Table ``key`` as data: rows (pooled over seeds) with each metric's interval and paired
    difference to the reference, and the study's claims printed under it (Holm-adjusted over
    all the study's claims, :meth:`StudyResults.claims`)."""
    from hpp.config import get_data_config

    study = results.study
    spec = TABLES[key]
    ref = resolve_row(study, study.reference_variant.name)
    prefixes = _table_prefixes(study, spec)
    if key == "table7" and study.eval.closed_loop_scenarios == 0:
        prefixes = []  # closed loop switched off: an empty table that says so
    multi = len(prefixes) > 1
    rows, missing = [], []
    for row in results.rows:
        if key not in row.tables:
            continue
        for prefix in prefixes:
            if not _row_has(row, prefix, study.eval.closed_loop_plans):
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
            seeds = sorted({s for m in metrics.values() if m is not None for s in m["seeds"] if s is not None})
            rows.append(
                {
                    "row": label,
                    "name": row.name,
                    "kind": row.kind,
                    "plan": prefix,
                    "paper": row.paper,
                    "change": row.change,
                    "against": row.against,
                    "guidance": row.guidance if prefix in ("refined", "cl") else None,
                    "note": row.note,
                    "seeds": seeds,
                    "seeds_planned": row.seeds,
                    "metrics": metrics,
                    "difference_to_reference": diffs,
                }
            )
    # Measurable columns only (e.g. no L2 @5 s with a 3 s plan).
    columns = [c for c in spec.columns if any(r["metrics"][c] is not None for r in rows)] or list(spec.columns)
    for r in rows:
        r["metrics"] = {c: r["metrics"][c] for c in columns}
        r["difference_to_reference"] = {c: r["difference_to_reference"][c] for c in columns}
    claims = [c for c in results.claims() if c["table"] == key]
    note = spec.note if prefixes or key != "table7" else "Closed loop switched off (eval.closed_loop_scenarios: 0)."
    if key == "table11":
        data_cfg = get_data_config(study.preset)
        note += f" The full planning horizon of `{study.preset}` is {data_cfg.plan_steps * data_cfg.dt:g} s."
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
        "num_claims": len(study.claims),
        "alpha": 1.0 - study.eval.confidence,
    }


def _evaluated(results: StudyResults, row: Row, prefix: str) -> bool:
    if prefix in CLOSED_LOOP_PREFIXES:
        plan = StudyResults._plan_of(row, CLOSED_LOOP_PREFIXES[prefix])
        return any((run, plan) in results.closed_loop for _, run in row.runs)
    return any(run in results.open_loop for _, run in row.runs)


def _fmt_p(p: float | None) -> str:
    if p is None or not math.isfinite(p):
        return "n/a"
    return f"{p:.2g}" if p >= 0.001 else f"{p:.1e}"


def format_table(table: dict, study: StudyConfig) -> str:
    """Markdown of :func:`build_table`'s dict."""
    cols = table["columns"]
    specs = {c: metric_spec(_metric_key(table["rows"][0]["plan"] if table["rows"] else "raw", c)) for c in cols}
    conf = int(round(100 * study.eval.confidence))
    lines = [
        f"### {table['title']}",
        "",
        f"Study `{study.name}`: preset `{study.preset}`, {study.steps} optimiser steps per run "
        f"(batch {study.train.get('batch_size', 8)}: {study.steps * int(study.train.get('batch_size', 8)):,} "
        f"samples seen per run), seeds {list(study.seeds)} per variant unless a row says otherwise; reference "
        f"row `{table['reference']}`. Every value is pooled over the row's seeds: mean [{conf} % interval, "
        "scenario bootstrap of the per-sample seed means].",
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
    header = (
        ["Row", "Changes", "Paper"]
        + (["Guidance"] if guidance else [])
        + [table["labels"][c] for c in cols]
        + ["Seeds", "Samples"]
    )
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in table["rows"]:
        n = max((m["num_samples"] for m in r["metrics"].values() if m is not None), default=0)
        s = max((m["num_scenarios"] for m in r["metrics"].values() if m is not None), default=0)
        count = f"{s} scen." if r["plan"].startswith("cl") else f"{n} / {s} scen."
        change = r["change"] or ("— (reference)" if r["name"] == table["reference"] else (r["note"] or "—"))
        if r["change"] and r["against"] and r["against"] != table["reference"]:
            change += f" (vs {r['against']})"
        seeds = ", ".join(str(x) for x in r["seeds"]) if r["seeds"] else "—"
        lines.append(
            "| "
            + " | ".join(
                [r["row"], change, r["paper"] or ""]
                + ([r["guidance"] or "—"] if guidance else [])
                + [_fmt_interval(r["metrics"][c], specs[c]) for c in cols]
                + [seeds, count]
            )
            + " |"
        )
    diff_rows = [r for r in table["rows"] if r["name"] != table["reference"]]
    if diff_rows:
        lines += [
            "",
            f"Paired difference to `{table['reference']}` (row minus reference on the same samples / "
            f"scenarios, seed s with seed s, pooled over the common seeds), mean [{conf} % interval]; "
            "the seed range (max - min of the per-seed differences) is in the JSON and under each claim:",
            "",
        ]
        header = ["Row"] + [f"Δ {table['labels'][c]}" for c in cols]
        lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        for r in diff_rows:
            lines.append(
                "| "
                + " | ".join(
                    [r["row"]] + [_fmt_interval(r["difference_to_reference"][c], specs[c], signed=True) for c in cols]
                )
                + " |"
            )
    if table["missing"]:
        lines += ["", "Not evaluated yet: " + ", ".join(table["missing"]) + "."]
    if table["claims"]:
        alpha = table["alpha"]
        lines += [
            "",
            f"Claims of the paper. Holm-Bonferroni over all {table['num_claims']} claims of the study "
            f"(family-wise α = {alpha:g}; p: two-sided scenario-bootstrap p of a zero effect). A claim is "
            f"**reproduced** when the {conf} % interval of the pooled effect excludes zero in the paper's "
            f"direction, its Holm-adjusted p < {alpha:g} and the seed range of the effect is smaller than "
            "the effect; **not reproduced** when the same holds the other way; else **inconclusive** "
            "(with the condition that failed):",
            "",
        ]
        for c in table["claims"]:
            spec = metric_spec(c["metric"])
            d = c["difference"]
            effect = _fmt_interval(d, spec, signed=True)
            if d is None:
                seeds = "seeds n/a"
            else:
                per_seed = ", ".join(
                    f"{x * spec.scale:+.{spec.digits}f}" if math.isfinite(x) else "n/a" for x in d["per_seed"]
                )
                spread = d["seed_range"]
                spread_text = f"{spread * spec.scale:.{spec.digits}f}" if math.isfinite(spread) else "n/a"
                seeds = f"seeds {d['seeds']}: per seed {per_seed}, range {spread_text}"
            lines.append(
                f"- {c['statement']} ({c['paper']}): **{c['verdict']}**. Paper: {c['paper_direction']}. "
                f"Ours, {c['metric']}: {effect}; {seeds}; p = {_fmt_p(c['p_value'])}, "
                f"Holm-adjusted p = {_fmt_p(c['p_holm'])}."
            )
    notes = {r["name"]: r["note"] for r in table["rows"] if r["note"] and r["change"]}
    if notes:
        lines += [""] + [f"- *{name}*: {note}" for name, note in notes.items()]
    return "\n".join(lines) + "\n"


def plot_study(
    results: StudyResults, path: Path, panels: Sequence[str] | None = None, differences: bool = False
) -> Path:
    """One PNG: a panel per metric with every row's seed-pooled mean and its interval (error
    bars) and each seed's own mean (small crosses: the seed spread). ``differences``: each row's
    paired difference to the reference instead (a line at zero). Guidance rows are left out of
    the prediction panels (their predictions are their base variant's)."""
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
            per_seed = [spec.scale * x for x in d.get("per_seed", []) if math.isfinite(x)]
            if len(per_seed) > 1:
                ax.plot(per_seed, [i] * len(per_seed), "x", color="black", ms=3, alpha=0.7)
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
