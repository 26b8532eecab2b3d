"""`hpp eval` with a model that has the occupancy-flow heads fills every column of the paper's
Table 5 for HPP (AUC-obs., AUC-occ., EPE-f., AUC-FT and the soft-IoUs), constant velocity
beside it (which has no occluded prediction); a model without the heads leaves the occluded
columns empty."""

from __future__ import annotations

import json

import pytest
import torch

from hpp.cli import main as hpp_main
from hpp.metrics.occupancy_flow import OCC_FLOW_KEYS
from hpp.presets import build_model, get_preset


def _checkpoint(tmp_path, preset: str):
    torch.manual_seed(0)
    model = build_model(get_preset(preset))
    path = tmp_path / f"{preset}.pt"
    torch.save(
        {
            "format": "hpp-checkpoint-v1",
            "preset": preset,
            "train_cfg": {"preset": preset, "network_version": 2},
            "state_dict": model.state_dict(),
        },
        path,
    )
    return path


def _table5_row(text: str, method: str) -> list[str]:
    table = text[text.index("Occupancy flow (Table 5") :]
    line = next(line for line in table.splitlines() if line.startswith(method + " "))
    return [cell.strip() for cell in line.split("|")[1:]]


@pytest.mark.parametrize("preset, heads", [("womd_occflow_small", True), ("tiny", False)])
def test_eval_fills_table5_for_a_model_with_the_heads(shared_data, tmp_path, capsys, preset, heads):
    out = tmp_path / "metrics.json"
    code = hpp_main(
        [
            "eval",
            "--checkpoint",
            str(_checkpoint(tmp_path, preset)),
            "--data",
            str(shared_data / "womd" / "scenario"),
            "--out",
            str(out),
            "--batch-size",
            "2",
        ]
    )
    assert code == 0
    results = json.loads(out.read_text())
    printed = capsys.readouterr().out
    row = _table5_row(printed, "HPP")
    cv = _table5_row(printed, "Constant velocity")
    assert len(row) == 7
    if heads:
        assert set(results["occupancy"]) == set(OCC_FLOW_KEYS)
        assert "-" not in row, row
    else:
        assert "auc_occluded" not in results["occupancy"] and row[1] == "-"
    # Constant velocity: flow but no occluded occupancy.
    assert {"epe", "flow_grounded_auc"} <= set(results["constant_velocity"]["occupancy"])
    assert cv[1] == "-" and cv[2] != "-" and cv[3] != "-"
    # Paired differences against constant velocity, with intervals over scenarios, for every
    # Table 5 column both sides have (constant velocity has no occluded occupancy).
    paired = results["paired_vs_constant_velocity_95ci"]
    table5_keys = {"occ_auc", "occ_iou", "flow_epe", "flow_traced_auc", "flow_traced_iou"}
    assert table5_keys <= set(paired) if heads else {"occ_auc", "occ_iou"} <= set(paired)
    assert "occ_auc_occluded" not in paired and "collision" in paired
    for diff in paired.values():
        assert diff["low"] <= diff["mean"] <= diff["high"] or diff["num_samples"] == 0
    assert "Paired differences HPP - constant velocity" in printed
