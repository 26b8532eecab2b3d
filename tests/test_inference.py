"""Checkpoints: the shipped one loads as the preset it was trained with, and a checkpoint made
before a later network switch existed loads with that switch off."""
from __future__ import annotations

import torch

from hpp.inference import LATER_SWITCHES, load_checkpoint
from hpp.paths import DEFAULT_CHECKPOINT
from hpp.presets import build_model, get_preset


def test_shipped_checkpoint_loads_with_every_weight():
    model, preset = load_checkpoint()
    state = torch.load(DEFAULT_CHECKPOINT, map_location="cpu", weights_only=False)["state_dict"]
    assert set(model.state_dict()) == set(state)
    assert not model.training and preset.name == "tiny"


def test_checkpoint_without_a_later_switch_loads_with_it_off(tmp_path):
    old = build_model(get_preset("tiny", occ_mask_prior=False))
    assert "occformer.mask_prior_weight" not in old.state_dict()
    path = tmp_path / "old.pt"
    torch.save({"format": "hpp-checkpoint-v1", "preset": "tiny", "train_cfg": {"preset": "tiny"},
                "state_dict": old.state_dict()}, path)
    model, preset = load_checkpoint(path)
    assert preset.model.occ_mask_prior is False
    for name, value in old.state_dict().items():
        assert torch.equal(model.state_dict()[name], value), name
    # A checkpoint with the switch's weights keeps it on.
    new = build_model(get_preset("tiny"))
    torch.save({"format": "hpp-checkpoint-v1", "preset": "tiny", "train_cfg": {"preset": "tiny"},
                "state_dict": new.state_dict()}, path)
    assert load_checkpoint(path)[1].model.occ_mask_prior is True
    assert set(LATER_SWITCHES) == {"occ_mask_prior"}
