"""The occupancy-flow preset trains: a few optimiser steps of ``womd_occflow_small`` on a real
batch (the benchmark's 256 x 256 grid, 8 frames, 33 agents) lower the flow loss."""

from __future__ import annotations

import torch

from hpp.data.batch import collate
from hpp.data.dataset import ScenarioDataset
from hpp.losses.hpp_loss import HPPLoss
from hpp.presets import build_model, get_preset


def test_twenty_steps_lower_the_flow_loss_on_a_real_batch(shared_data):
    """The trainer's objective (every term, default weights), AdamW lr 2e-3, one thread (the
    numbers depend on the reduction order). Sample 37 of the train split, a scene with moving
    traffic: the flow L1 goes 13.5 -> 10.1 cells in 20 steps (0.75) and the total loss 86 -> 38.
    The flow head starts at the modes' flow, so the drop is the network learning the flow, not
    a head leaving a bad initialisation."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(0)
        preset = get_preset("womd_occflow_small", dropout=0.0)
        dataset = ScenarioDataset(shared_data / "womd" / "scenarionet", preset.data, split="train")
        batch = collate([dataset[37]])
        model = build_model(preset).train()
        criterion = HPPLoss(occupancy_frames=preset.data.occupancy_frames)  # as the trainer
        optimizer = torch.optim.AdamW(model.parameters(), lr=2e-3)
        flow, total = [], []
        for _ in range(21):
            optimizer.zero_grad()
            terms = criterion(model(batch), batch)
            terms["loss"].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
            optimizer.step()
            flow.append(float(terms["flow"].detach()))
            total.append(float(terms["loss"].detach()))
    finally:
        torch.set_num_threads(threads)
    assert {"observed_xe", "occluded_xe", "flow", "flow_trace"} <= set(terms)
    assert flow[20] <= 0.85 * flow[0], flow
    assert total[20] <= 0.6 * total[0], total
