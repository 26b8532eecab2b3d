"""Prediction (Fig. 8) and attention-mask (Fig. 6) figures, and `hpp render` with the shipped model."""
from __future__ import annotations

import matplotlib.image as mpimg
import numpy as np
import torch

from hpp.cli import main as hpp_main
from hpp.data.batch import collate
from hpp.data.dataset import ScenarioDataset
from hpp.inference import predict
from hpp.paths import DEFAULT_CHECKPOINT
from hpp.presets import build_model, get_preset
from hpp.viz.prediction import render_attention_masks, render_prediction


def _not_blank(path) -> bool:
    pixels = mpimg.imread(path)
    return path.stat().st_size > 10_000 and float(np.std(pixels[..., :3])) > 0.02


def test_prediction_and_mask_figures(shared_data, tmp_path):
    torch.manual_seed(0)
    preset = get_preset("tiny")
    model = build_model(preset).eval()
    dataset = ScenarioDataset([shared_data / "womd" / "scenario" / "womd_scenario_input.tfrecord"], preset.data)
    batch = collate([dataset[0]])
    prediction = predict(model, batch, preset.data, preset.refine)
    assert prediction.refined_plan is not None and torch.isfinite(prediction.refined_plan).all()
    png = render_prediction(batch, prediction, tmp_path / "pred.png", occupancy_frames=preset.data.occupancy_frames)
    with torch.no_grad():
        masks = render_attention_masks(batch, model(batch), tmp_path / "masks.png")
    assert _not_blank(png) and _not_blank(masks)


def test_render_command_uses_the_shipped_checkpoint(shared_data, tmp_path):
    assert DEFAULT_CHECKPOINT.exists(), "the trained checkpoint must ship with the package"
    out = tmp_path / "render.png"
    code = hpp_main(["render", str(shared_data / "womd" / "scenario" / "womd_scenario_input.tfrecord"),
                     "--out", str(out), "--masks", str(tmp_path / "masks.png")])
    assert code == 0 and _not_blank(out) and _not_blank(tmp_path / "masks.png")
