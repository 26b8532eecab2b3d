"""One change per study row (hpp.study.changes) and the Vanilla IL switch
(ModelConfig.planner_imitation): the v2 study file's rows each differ from the row they name in
exactly their one named switch group (the two Table 6 baselines are the documented
exceptions); a row that changes more, less or something else is refused; the imitation
planner builds, trains a step, and its plan reads neither GTFormer nor the occupancy."""

from __future__ import annotations

from dataclasses import fields, replace
from pathlib import Path

import pytest
import torch

from hpp.errors import StudyError
from hpp.study import load_study, study_from_dict
from hpp.study.changes import CHANGES, check_one_change, row_settings

REPO = Path(__file__).resolve().parents[2]
V2 = REPO / "benchmarks" / "study_v2.yaml"


def _small(**variant) -> dict:
    return {
        "name": "one-change",
        "preset": "tiny",
        "steps": 10,
        "data": ["unused.pkl"],
        "require_one_change": True,
        "train": {"checkpoint_every_n_steps": 10},
        "variants": [{"name": "HPP"}, {"name": "X", **variant}],
    }


def test_every_v2_row_changes_exactly_its_named_switch_group():
    study = load_study(V2)
    found = check_one_change(study)
    rows = [v.name for v in study.variants[1:]] + [g.name for g in study.guidance_rows]
    assert sorted(found) == sorted(rows)  # every row but the reference names its change
    for name, info in found.items():
        change = CHANGES[info["change"]]
        assert set(info["diff"]) == set(change.settings), name
        assert all(info["diff"][k][1] == v for k, v in change.settings.items()), name
        if len(change.settings) > 1 and not change.baseline:
            # A paper row with two of the paper's switches (Table 9 rows 3, 6, 9) or our three
            # priors: one design each, named so.
            assert name.startswith(("T9-", "Occupancy priors")), name
    baselines = {name for name, info in found.items() if info["baseline"]}
    assert baselines == {"Vanilla IL", "GameFormer-style"}
    assert all(CHANGES[found[name]["change"]].why for name in baselines)
    # The issue's two complaints: Table 9 row 3 leaves our priors on and they have their own row;
    # Vanilla IL has no GTFormer ego query and no refinement.
    assert set(found["T9-3"]["diff"]) == {"model.occ_motion_fusion", "model.occ_agent_conditioned"}
    assert set(found["Occupancy priors"]["diff"]) == {
        "model.occ_trajectory_prior",
        "model.occ_mask_prior",
        "model.occ_flow_prior",
    }
    vanilla = found["Vanilla IL"]["diff"]
    assert vanilla["model.planner_imitation"] == [False, True] and vanilla["refine"] == ["both", "raw"]
    assert found["No L_col"]["against"] == "T11-2 no guidance"
    assert set(found["No L_col"]["diff"]) == {"loss.collision_weight"}


def test_v2_study_file_protocol():
    study = load_study(V2)
    assert study.require_one_change and study.steps >= 6000
    assert all(len(study.seeds_of(v)) >= 3 for v in study.variants)
    assert len(study.runs()) == 27 and study.total_steps() == 27 * study.steps
    # Table 11: every row of the paper (0 = HPP, 1 = No L_col, 2-6 guidance rows) and its claims
    # on the full planning horizon.
    assert {g.guidance for g in study.guidance_rows} == {
        "occupancy_most_likely",
        "occupancy",
        "modes",
        "most_likely",
        "none",
    }
    t11 = [c for c in study.claims if c.table == "table11"]
    assert t11 and all(c.metric in ("refined.collision", "refined.plan_ade") for c in t11)
    assert {c.table for c in study.claims} == {"table6", "table7", "table9", "table10", "table11"}
    # Enough resamples for Holm over every claim to be able to reject at 1 - confidence.
    alpha = 1 - study.eval.confidence
    assert 2 / (study.eval.bootstrap_resamples + 1) * len(study.claims) < alpha
    assert "raw" in study.eval.closed_loop_plans  # Vanilla IL (unrefined) vs HPP's raw plan


@pytest.mark.parametrize(
    "variant, message",
    [
        # v1's Table 9 row 3: the ablation also turns off our priors.
        ({"ablation": "T9-3", "changes": "T9-3"}, "also changes model.occ_flow_prior"),
        ({"model_overrides": {"occ_motion_fusion": False}, "changes": "T9-3"}, "does not change"),
        ({"loss": {"collision_weight": 0.5}, "changes": "no-L_col"}, "sets loss.collision_weight to 0.5"),
        # v1's Vanilla IL: the paper's planner without interactions, refined.
        (
            {"ablation": "T9-9", "loss": {"collision_weight": 0}, "guidance": "none", "changes": "vanilla-il"},
            "also changes model.planner_motion",
        ),
        ({"ablation": "T10-mask"}, "does not say what it changes"),
        ({"ablation": "T10-mask", "changes": "T10-masks"}, "unknown change"),
        ({"ablation": "T10-mask", "changes": "T10-mask", "against": "Y"}, "not a row"),
    ],
)
def test_a_row_that_is_not_its_one_change_is_refused(variant, message):
    with pytest.raises(StudyError, match=message):
        study_from_dict(_small(**variant))


def test_one_change_check_is_off_for_a_v1_style_study():
    values = _small(ablation="T9-3")
    values["require_one_change"] = False
    study = study_from_dict(values)
    assert check_one_change(study) == {}
    diff = row_settings(study, "X").diff(row_settings(study, "HPP"))
    assert len(diff) == 5  # what v1's row 3 changed


def _scaled(out, factor: float):
    """A copy of a model output dataclass with every tensor field scaled (None kept)."""
    return replace(
        out, **{f.name: getattr(out, f.name) * factor for f in fields(out) if torch.is_tensor(getattr(out, f.name))}
    )


def _scramble_gtformer_and_occupancy(model) -> None:
    """Every GTFormer level's queries, trajectories and scores and MS-OccFormer's outputs
    replaced by scaled copies (the network still runs; anything that reads them moves)."""
    level, occformer = model.gtformer.level, model.occformer.forward
    model.gtformer.level = lambda *a, **k: _scaled(level(*a, **k), 7.0)
    model.occformer.forward = lambda *a, **k: _scaled(occformer(*a, **k), 5.0)


@pytest.fixture
def tiny_batch(shared_data):
    from hpp.config import get_data_config
    from tests.helpers.model import real_batch

    dc = get_data_config("tiny")
    return dc, real_batch(shared_data, dc, 2, 0)


def test_vanilla_il_builds_trains_a_step_and_plans_without_gtformer(tiny_batch):
    from hpp.losses.hpp_loss import HPPLoss, LossConfig
    from hpp.model import HPP
    from hpp.model.config import get_model_config

    dc, batch = tiny_batch
    torch.manual_seed(0)
    model = HPP(get_model_config("tiny", dc, ablation="vanilla-il"))
    assert model.cfg.planner_imitation and not model.cfg.collision_loss
    assert len(model.planner.layers) == 0 and not hasattr(model.planner, "gt_fusion")
    # One imitation-only step (the study's Vanilla IL loss: only L_plan): the plan's loss falls,
    # and no gradient reaches GTFormer, MS-OccFormer or H_occ.
    loss_fn = HPPLoss(
        LossConfig(imitation_weight=0, collision_weight=0, occupancy_weight=0, mask_weight=0), dc.occupancy_frames
    )
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-4)
    model.eval()  # the plan loss before and after the step without dropout
    with torch.no_grad():
        before = loss_fn(model(batch), batch)["plan"]
    model.train()
    terms = loss_fn(model(batch), batch)
    terms["loss"].backward()
    for name, p in model.named_parameters():
        if name.startswith(("gtformer.", "occformer.", "occ_fusion.")):
            assert p.grad is None or p.grad.abs().sum() == 0, name
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.planner.query.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.scene_encoder.parameters())
    optimiser.step()
    model.eval()
    with torch.no_grad():
        out = model(batch)
        after = loss_fn(out, batch)["plan"]
    assert out.plan.shape == (2, dc.plan_steps, 3) and torch.isfinite(out.plan).all()
    assert after < before
    # GTFormer's ego query (and everything else of GTFormer and the occupancy) is not read.
    _scramble_gtformer_and_occupancy(model)
    with torch.no_grad():
        moved = model(batch)
    assert torch.equal(moved.plan, out.plan)
    assert not torch.allclose(moved.trajectories, out.trajectories)  # the scramble took effect


def test_the_paper_planner_does_read_gtformer(tiny_batch):
    """The same probe on full HPP: its plan moves with GTFormer's and the occupancy's outputs
    (so the probe above can fail)."""
    from hpp.model import HPP
    from hpp.model.config import get_model_config

    dc, batch = tiny_batch
    torch.manual_seed(0)
    model = HPP(get_model_config("tiny", dc)).eval()
    with torch.no_grad():
        plan = model(batch).plan
    _scramble_gtformer_and_occupancy(model)
    with torch.no_grad():
        assert not torch.allclose(model(batch).plan, plan)


def test_table11_row6_guidance_is_occupancy_with_the_most_likely_mode():
    from hpp.refine.config import GUIDANCE, RefineConfig

    row6 = RefineConfig().for_guidance("occupancy_most_likely")
    assert row6.use_occupancy and row6.motion_guidance == "most_likely"
    assert len(set(GUIDANCE.values())) == len(GUIDANCE)  # every Table 11 guidance is its own setting
    assert CHANGES["guidance-occupancy-most-likely"].settings == {"refine": "occupancy_most_likely"}
