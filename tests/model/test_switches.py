"""Each paper switch changes the computation its table row names, and nothing else leaks in."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from hpp.config import get_data_config
from hpp.model import HPP
from hpp.model.config import get_model_config
from hpp.presets import get_preset
from tests.helpers.model import shared_state


def build(**changes) -> tuple[HPP, object]:
    dc = get_data_config("tiny")
    torch.manual_seed(0)
    return HPP(get_model_config("tiny", dc, **changes)).eval(), dc


def test_h_occ_is_built_from_the_scored_joint_occupancy(make_batch):
    """Cause 5: H_occ (Mode2Occ's features) comes from sigmoid(occ_joint_logits), the occupancy
    the metrics score and the refinement uses, max-pooled to the decode grid; the prior-free
    decode-grid logits are no longer what GTFormer and the planner read."""
    model, dc = build()
    batch = make_batch(dc, 2, 0)
    seen = {}
    original = model.occ_fusion.forward
    model.occ_fusion.forward = lambda prob, *a: seen.setdefault("prob", prob) is not None and original(prob, *a)
    with torch.no_grad():
        out = model(batch)
    expected = F.adaptive_max_pool2d(torch.sigmoid(out.occ_joint_logits), model.cfg.decode_hw)
    assert torch.allclose(seen["prob"], expected)
    # The trajectory prior reaches the planner through H_occ now (it only enters O^, not the
    # decode-grid logits): a different prior weight changes the plan with "joint" only.
    for source, changes_plan in (("joint", True), ("decode", False)):
        a, _ = build(h_occ_source=source)
        b, _ = build(h_occ_source=source)
        shared_state(a, b)
        with torch.no_grad():
            b.occformer.prior_weight.fill_(3.0)
            pa, pb = a(batch).plan, b(batch).plan
        assert (not torch.allclose(pa, pb, atol=1e-6)) == changes_plan, source


@pytest.mark.parametrize("row", ["T9-2", "T9-3"])
def test_table9_rows_remove_trajectories_from_the_occupancy_path(make_batch, row):
    """Cause 6: without motion fusion no trajectory reaches MS-OccFormer (our priors splat the
    trajectories, so these rows turn them off too); the full model does use them."""
    full, dc = build()
    ablated, _ = build(ablation=row)
    batch = make_batch(dc, 1, 2)
    for model, uses_trajectories in ((full, True), (ablated, False)):
        with torch.no_grad():
            a = model(batch).occ_joint_logits
            original = model.occformer.forward
            # The same network, but every trajectory handed to MS-OccFormer moved by 3 m.
            model.occformer.forward = lambda q_b, q_a, av, jv, qm, traj, *rest: original(
                q_b, q_a, av, jv, qm, traj + 3.0, *rest
            )
            b = model(batch).occ_joint_logits
            del model.occformer.forward
        assert torch.allclose(a, b) != uses_trajectories, row


def test_plain_hpp_has_no_ego_status_and_hpp_ego_uses_only_speed_and_heading(make_batch):
    """Cause 7: the default is the paper's plain HPP (no ego status); HPP‡ (``HPP-ego``) reads
    {v, psi} only, so the current acceleration and yaw rate cannot leak into the plan."""
    plain, dc = build()
    assert not any(name.startswith("planner.status") for name, _ in plain.named_parameters())
    batch = make_batch(dc, 2, 1)
    ego, _ = build(**{"planner_ego_status": True})
    assert ego.planner.status_columns.numel() == 2
    with torch.no_grad():
        before = ego(batch).plan
        batch.ego_status[:, 3:5] += torch.tensor([2.0, 0.3])  # acceleration, yaw rate
        assert torch.equal(ego(batch).plan, before)
        batch.ego_status[:, 2] += 3.0  # speed
        assert not torch.allclose(ego(batch).plan, before)
    assert get_preset("tiny", ablation="HPP-ego").model.planner_ego_status


def test_table11_switches_reach_the_loss_and_the_refinement():
    """Cause 6: ``collision_loss`` zeroes L_col's weight in the trainer's loss; ``guide_*`` set
    the preset's refinement guidance."""
    pytest.importorskip("lightning")
    from hpp.train import HPPLightningModule, TrainConfig

    for row, weight in (("T11-0", 1.0), ("T11-1", 0.0), ("T11-2", 1.0)):
        module = HPPLightningModule(TrainConfig(preset="tiny", ablation=row))
        assert module.criterion.cfg.collision_weight == weight, row
    for row, occupancy, motion in (
        ("T11-0", True, "full"),
        ("T11-1", False, "none"),
        ("T11-3", False, "most_likely"),
        ("T11-5", True, "none"),
        ("T11-6", True, "most_likely"),
    ):
        refine = get_preset("tiny", ablation=row).refine
        assert (refine.use_occupancy, refine.motion_guidance) == (occupancy, motion), row
