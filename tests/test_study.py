"""hpp study (protocol v2): a micro study end to end (tiny preset, 2 variants x 3 seeds, 3
optimiser steps per run, 8 val samples, 2 closed-loop scenarios of 10 steps, three guidance rows
incl. Table 11 row 6) that writes the v2 tables (rows pooled over seeds, one named change per
row, claims with seed spread and Holm-adjusted p); resumability (a second invocation does
nothing; a study missing one seed shows the others, then a run killed mid-training continues
and the tables end identical); the paired difference of a row with itself; the v1 and v2 study
files; study-file checks."""

from __future__ import annotations

import hashlib
import json
import math
import shutil
from pathlib import Path
from types import SimpleNamespace

import pytest

pytest.importorskip("lightning")

from hpp.errors import StudyError  # noqa: E402
from hpp.study import load_results, load_study, run_study, study_from_dict, study_rows  # noqa: E402
from hpp.study.config import TABLE_KEYS  # noqa: E402
from hpp.study.stats import holm  # noqa: E402
from hpp.study.training import ensure_trained  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
STEPS = 3
RUN_IDS = ["hpp_s0", "hpp_s1", "hpp_s2", "vanilla-il_s0", "vanilla-il_s1", "vanilla-il_s2"]
METRICS = [
    "raw.collision",
    "raw.l2_1s",
    "raw.l2_3s",
    "raw.plan_ade",
    "refined.collision",
    "refined.collision_1s",
    "refined.l2_3s",
    "min_ade",
    "min_fde",
    "occ_auc",
    "occ_iou",
    "cl.success",
    "cl.progress",
    "cl.pos_err_3s",
]


def _micro(data: list[str]) -> dict:
    return {
        "name": "micro",
        "preset": "tiny",
        "steps": STEPS,
        "seeds": [0, 1, 2],
        "require_one_change": True,
        "data": data,
        "train": {
            "batch_size": 2,
            "checkpoint_every_n_steps": 1,
            "anchor_samples": 20,
            "num_workers": 0,
            "train_batches_per_epoch": 3,
        },
        "max_train_samples": 12,
        "max_val_samples": 2,
        "val_batches": 1,
        "eval": {
            "max_eval_samples": 8,
            "batch_size": 4,
            "closed_loop_scenarios": 2,
            "closed_loop_max_steps": 10,
            "closed_loop_plans": ["refined", "raw"],
            "bootstrap_resamples": 200,
        },
        "variants": [
            {"name": "HPP", "paper": "Table 9 ID 0"},
            {
                "name": "Vanilla IL",
                "paper": "Table 6 Vanilla IL",
                "changes": "vanilla-il",
                "model_overrides": {"planner_imitation": True},
                "loss": {"imitation_weight": 0, "collision_weight": 0, "occupancy_weight": 0, "mask_weight": 0},
                "guidance": None,
                "tables": ["table6", "table9"],
            },
        ],
        "guidance_rows": [
            {"name": "Occ. only", "guidance": "occupancy", "paper": "Table 11 row 5", "changes": "guidance-occupancy"},
            {"name": "No guidance", "guidance": "none", "paper": "Table 11 row 2", "changes": "guidance-none"},
            {
                "name": "Occ. + most-likely",
                "guidance": "occupancy_most_likely",
                "paper": "Table 11 row 6",
                "changes": "guidance-occupancy-most-likely",
            },
        ],
        "claims": [
            {
                "statement": "motion guidance lowers collisions",
                "paper": "Table 11 rows 0 vs 5",
                "table": "table11",
                "row": "Occ. only",
                "reference": "HPP",
                "metric": "refined.collision",
            },
            {
                "statement": "HPP collides less than Vanilla IL",
                "paper": "Table 6",
                "table": "table6",
                "row": "Vanilla IL",
                "reference": "HPP",
                "metric": "raw.collision",
            },
            {
                "statement": "HPP succeeds more often",
                "paper": "Table 7",
                "table": "table7",
                "row": "Vanilla IL",
                "reference": "HPP",
                "metric": "cl_raw.success",
            },
        ],
    }


def _hashes(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _tables(results: Path) -> dict[str, dict]:
    return {key: json.loads((results / f"study_{key}.json").read_text()) for key in TABLE_KEYS}


@pytest.fixture(scope="module")
def micro(tmp_path_factory, manifest, shared_data):
    """The micro study, run once: 2 train + 2 val WOMD scenarios (91 steps, real ego)."""
    picks = {"train": [], "val": []}
    for row in manifest:
        if (
            row["dataset"] == "waymo"
            and row["n_steps"] == "91"
            and row["has_sdc"] == "True"
            and row["file"].endswith(".pkl")
            and len(picks[row["split"].strip()]) < 2
        ):
            picks[row["split"].strip()].append(str(shared_data / row["file"]))
    study = study_from_dict(_micro(picks["train"] + picks["val"]))
    out = tmp_path_factory.mktemp("study")
    log = run_study(study, out, out / "results", progress=False)
    return SimpleNamespace(
        study=study,
        out=out,
        log=log,
        tables=_tables(out / "results"),
        runs=_hashes(out / "runs"),
        evals=_hashes(out / "eval"),
    )


def test_micro_study_writes_every_table_with_intervals(micro):
    assert micro.log["trained"] == RUN_IDS and not micro.log["resumed"] and not micro.log["eval_cached"]
    results = micro.out / "results"
    for key in TABLE_KEYS:
        assert (results / f"study_{key}.md").read_text().startswith("### ")
    for name in ("study.png", "study_differences.png"):
        png = (results / name).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000, name
    # One row per variant (pooled over its seeds), one per guidance row; the raw plan of
    # Vanilla IL (no refinement) is its only plan, open and closed loop.
    expected = {
        "table6": {"HPP · raw", "HPP · refined (both)", "Vanilla IL · raw", "Constant velocity"},
        "table7": {
            "HPP · refined (both)",
            "HPP · raw",
            "Vanilla IL · raw",
            "Occ. only · refined (occupancy)",
            "No guidance · refined (none)",
            "Occ. + most-likely · refined (occupancy_most_likely)",
            "Constant velocity",
        },
        "table9": {"HPP", "Vanilla IL", "Constant velocity"},
        "table10": {"HPP", "Constant velocity"},
        "table11": {"HPP", "Occ. only", "No guidance", "Occ. + most-likely", "Constant velocity"},
    }
    untrained = {"min_ade", "min_fde", "occ_auc", "occ_iou"}  # Vanilla IL trains only its plan
    for key, rows in expected.items():
        table = micro.tables[key]
        assert {r["row"] for r in table["rows"]} == rows, key
        assert not table["missing"]
        md = (results / f"study_{key}.md").read_text()
        for r in table["rows"]:
            assert f"| {r['row']} |" in md
            assert r["seeds"] == ([] if r["kind"] == "baseline" else [0, 1, 2]), (key, r["row"])
            for column, m in r["metrics"].items():
                if r["name"] == "Vanilla IL" and column in untrained:
                    assert m is None and r["difference_to_reference"][column] is None, (key, column)
                    continue
                assert m is not None, (key, r["row"], column)
                assert m["low"] <= m["mean"] <= m["high"], (key, r["row"], column, m)
                assert m["num_scenarios"] == 2
                if r["kind"] != "baseline":
                    assert len(m["per_seed"]) == 3 and math.isclose(m["mean"], sum(m["per_seed"]) / 3, abs_tol=1e-12)
            if r["name"] != "HPP":
                assert any(d is not None for d in r["difference_to_reference"].values()), (key, r["row"])
        # Each row names its one change (the reference says it is the reference).
        for r in table["rows"]:
            if r["kind"] == "guidance" or r["name"] == "Vanilla IL":
                assert r["change"] and r["change"] in md, (key, r["row"])
        assert "— (reference)" in md
    assert "plain imitation planner" in (results / "study_table6.md").read_text()
    # The 3 s plan of the tiny preset has no L2 @5 s: the column is left out, not printed empty.
    assert "l2_5s" not in micro.tables["table6"]["columns"]
    assert "collision" in micro.tables["table11"]["columns"]  # the full planning horizon
    claims = [c for t in micro.tables.values() for c in t["claims"]]
    assert len(claims) == 3
    adjusted = holm([c["p_value"] for c in claims])
    by_statement = {c["statement"]: c for c in claims}
    for c, p_holm in zip(claims, adjusted):
        assert c["num_claims"] == 3 and math.isclose(c["p_holm"], p_holm)
        assert c["p_holm"] >= c["p_value"]
        assert c["difference"]["seeds"] == [0, 1, 2] and len(c["difference"]["per_seed"]) == 3
        assert c["difference"]["seed_range"] >= 0
        assert c["verdict"] == "reproduced" or c["verdict"].startswith(("not reproduced", "inconclusive"))
        md = (results / f"study_{c['table']}.md").read_text()
        assert f"**{c['verdict']}**" in md and "Holm-adjusted p" in md and "Holm-Bonferroni over all 3 claims" in md
        assert c["paper_direction"] in md
    assert by_statement["HPP succeeds more often"]["paper_direction"].startswith("Vanilla IL worse than HPP: lower")


def test_vanilla_il_runs_build_the_imitation_planner(micro):
    """The Vanilla IL runs were trained with the imitation planner: their checkpoints build it
    (no planner layers), HPP's the paper's planner."""
    from hpp.inference import load_checkpoint

    model, preset = load_checkpoint(micro.out / "runs" / "vanilla-il_s0" / "model.pt")
    assert preset.model.planner_imitation and len(model.planner.layers) == 0
    full, _ = load_checkpoint(micro.out / "runs" / "hpp_s0" / "model.pt")
    assert not full.cfg.planner_imitation and len(full.planner.layers) == full.cfg.planner_layers


def test_second_invocation_trains_and_evaluates_nothing(micro):
    log = run_study(micro.study, micro.out, micro.out / "results", progress=False)
    assert log["trained"] == [] and log["resumed"] == [] and log["evaluated"] == []
    assert log["train_cached"] == RUN_IDS
    assert len(log["eval_cached"]) == len(micro.log["evaluated"])
    assert _hashes(micro.out / "runs") == micro.runs  # checkpoints, exports, markers untouched
    assert _hashes(micro.out / "eval") == micro.evals
    assert _tables(micro.out / "results") == micro.tables


def test_interrupted_study_continues_where_it_stopped(micro, tmp_path, monkeypatch):
    """The study stopped before one seed of its second variant (that run's outputs deleted):
    `only` keeps it there and the row pools the seeds it has; then that run, killed after 2 of
    its 3 steps, resumes; the final tables are the uninterrupted study's."""
    import lightning.pytorch as pl

    out = tmp_path / "study"
    shutil.copytree(micro.out, out)
    shutil.rmtree(out / "runs" / "vanilla-il_s2")
    for path in (out / "eval").glob("vanilla-il_s2.*"):
        path.unlink()
    shutil.rmtree(out / "results")

    log = run_study(micro.study, out, out / "results", only=["HPP"], progress=False)
    assert log["trained"] == [] and log["evaluated"] == [] and log["train_cached"] == ["hpp_s0", "hpp_s1", "hpp_s2"]
    partial = {r["row"]: r for r in _tables(out / "results")["table6"]["rows"]}
    assert partial["Vanilla IL · raw"]["seeds"] == [0, 1] and partial["HPP · raw"]["seeds"] == [0, 1, 2]

    class Killed(Exception):
        pass

    class KillAfterTwoSteps(pl.Callback):
        def on_train_batch_start(self, trainer, *args):
            if trainer.global_step == 2:  # step 2's checkpoint is written
                raise Killed()

    init = pl.Trainer.__init__

    def with_kill(self, *args, **kwargs):
        init(self, *args, **{**kwargs, "callbacks": [*kwargs.get("callbacks", []), KillAfterTwoSteps()]})

    monkeypatch.setattr(pl.Trainer, "__init__", with_kill)
    with pytest.raises(Killed):
        run_study(micro.study, out, out / "results", progress=False)
    monkeypatch.undo()
    run_dir = out / "runs" / "vanilla-il_s2"
    assert (run_dir / "checkpoints" / "last.ckpt").exists() and not (run_dir / "trained.json").exists()

    log = run_study(micro.study, out, out / "results", progress=False)
    assert log["trained"] == [] and log["resumed"] == ["vanilla-il_s2"]
    assert log["train_cached"] == [r for r in RUN_IDS if r != "vanilla-il_s2"]
    assert log["evaluated"] and all(label.startswith("vanilla-il_s2:") for label in log["evaluated"])
    assert _tables(out / "results") == micro.tables


def test_paired_difference_of_a_row_with_itself_is_exactly_zero(micro):
    results = load_results(micro.study, micro.out)
    measured = 0
    for row in study_rows(micro.study):
        for metric in METRICS:
            d = results.difference(row, row, metric)
            if d is None:
                continue
            measured += 1
            assert (d["mean"], d["low"], d["high"]) == (0.0, 0.0, 0.0), (row.name, metric)
            assert d["seed_range"] == 0.0 or (row.kind == "baseline" and math.isnan(d["seed_range"]))
            assert d["p_value"] == 1.0 and d["num_samples"] > 0
    assert measured > 30
    # ... while two different models are not identical on the same samples.
    rows = {r.name: r for r in study_rows(micro.study)}
    other = results.difference(rows["Vanilla IL"], rows["HPP"], "raw.l2_1s")
    assert other["mean"] != 0.0 and other["high"] > other["low"] and other["seed_range"] > 0


def test_default_study_file_is_valid_and_sized():
    study = load_study(REPO / "benchmarks" / "study_default.yaml")
    assert study.preset == "womd_small"
    runs = study.runs()
    assert len(runs) == 9 and study.total_steps() == 9 * study.steps
    assert [r.id for r in runs if r.variant.name == "HPP"] == ["hpp_s0", "hpp_s1"]
    names = {r.variant.name for r in runs}
    assert {"GameFormer-style", "Vanilla IL", "T9-3", "T9-6", "T9-9", "T10-mask"} <= names
    assert {g.guidance for g in study.guidance_rows} == {"occupancy", "modes", "most_likely", "none"}
    assert {c.table for c in study.claims} == set(TABLE_KEYS)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda d: d["variants"][1].update(ablation="T9-99"), "unknown ablation"),
        (lambda d: d["variants"][1].update(model_overrides={"planner_occc": False}), "unknown ModelConfig field"),
        (lambda d: d["variants"][1].update(guidance="occupancy+modes"), "guidance must be one of"),
        (lambda d: d["claims"][0].update(metric="refined.colision"), "unknown metric"),
        (lambda d: d["claims"][0].update(row="HPQ"), "no row 'HPQ'"),
        (lambda d: d.update(steps=4, train={**d["train"], "checkpoint_every_n_steps": 3}), "multiple of"),
        (lambda d: d["train"].update(epochs=3), "cannot be shared"),
        (lambda d: d.update(stpes=3), "unknown field"),
    ],
)
def test_study_file_errors_name_the_problem(change, message):
    values = _micro(["unused.pkl"])
    change(values)
    with pytest.raises(StudyError, match=message):
        study_from_dict(values)


def test_a_run_trained_with_another_configuration_is_an_error(micro):
    values = _micro(list(micro.study.data))
    values["train"]["lr"] = 1e-3
    changed = study_from_dict(values)
    with pytest.raises(StudyError, match="another configuration"):
        ensure_trained(changed, changed.runs()[0], list(changed.data), micro.out, progress=False)
    assert math.isfinite(micro.tables["table6"]["rows"][0]["metrics"]["collision"]["mean"])


def test_cli_plan_and_clear_errors(tmp_path, capsys):
    from hpp.cli import main

    assert main(["study", str(REPO / "benchmarks" / "study_default.yaml"), "--plan", "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert "9 runs = " in printed and "run hpp_s1: HPP (seed 1)" in printed and "22 claims" in printed
    bad = _micro(["unused.pkl"])
    bad["variants"][1]["ablation"] = "T9-99"
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    assert main(["study", str(tmp_path / "bad.json"), "--out", str(tmp_path / "out")]) == 2
    assert "unknown ablation 'T9-99'" in capsys.readouterr().err
    assert main(["study", str(tmp_path / "missing.yaml")]) == 2
    assert "study file not found" in capsys.readouterr().err
