"""Checkpoints of earlier network versions load with the defaults they were built with."""

import torch

from hpp.inference import load_checkpoint
from hpp.presets import build_model, get_preset


def test_checkpoint_of_network_version_1_loads_with_its_defaults(tmp_path, make_batch):
    """A checkpoint saved before network versions were recorded was built with ego status (all
    five columns) and H_occ from the decode-grid logits: it loads so, with identical outputs."""
    from hpp.model.config import NETWORK_VERSION_DEFAULTS

    legacy = NETWORK_VERSION_DEFAULTS[1]
    old = build_model(get_preset("tiny", **legacy)).eval()
    path = tmp_path / "v1.pt"
    torch.save(
        {
            "format": "hpp-checkpoint-v1",
            "preset": "tiny",
            "train_cfg": {"preset": "tiny"},
            "state_dict": old.state_dict(),
        },
        path,
    )
    model, preset = load_checkpoint(path)
    assert preset.model.planner_ego_status and preset.model.h_occ_source == "decode"
    assert preset.model.ego_status_features == legacy["ego_status_features"]
    batch = make_batch(preset.data, 1, 0)
    with torch.no_grad():
        assert torch.equal(model(batch).plan, old(batch).plan)
    # Today's defaults: no ego status, H_occ from the scored joint occupancy.
    assert not get_preset("tiny").model.planner_ego_status
    assert get_preset("tiny").model.h_occ_source == "joint"
