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
    code = hpp_main(
        [
            "render",
            str(shared_data / "womd" / "scenario" / "womd_scenario_input.tfrecord"),
            "--out",
            str(out),
            "--masks",
            str(tmp_path / "masks.png"),
        ]
    )
    assert code == 0 and _not_blank(out) and _not_blank(tmp_path / "masks.png")


def test_flow_image_colours_the_direction_of_motion_and_its_length():
    """Backward flow (d_col, d_row) points to where the occupant was: d_row > 0 (it came from
    below) is motion up the picture, hue 1/4; d_col < 0 (from the left) is motion to the right,
    hue 0; brightness is the length over the scale, times the weight."""
    from matplotlib.colors import rgb_to_hsv

    from hpp.viz.prediction import flow_image

    flow = torch.tensor([[[0.0, 5.0], [-5.0, 0.0], [0.0, 0.0], [0.0, -10.0]]]).numpy()  # (1, 4, 2)
    hsv = rgb_to_hsv(flow_image(flow, max_cells=10.0))
    assert np.allclose(hsv[0, 0], [0.25, 1.0, 0.5], atol=1e-6)
    assert np.allclose(hsv[0, 1], [0.0, 1.0, 0.5], atol=1e-6)
    assert hsv[0, 2, 2] == 0.0
    assert np.allclose(hsv[0, 3], [0.75, 1.0, 1.0], atol=1e-6)  # down, full
    weighted = rgb_to_hsv(flow_image(flow, 10.0, weight=np.array([[0.5, 0.0, 1.0, 1.0]])))
    assert np.isclose(weighted[0, 0, 2], 0.25) and weighted[0, 1, 2] == 0.0


def test_prediction_figure_shows_flow_and_occluded_occupancy_when_the_model_has_them(shared_data, tmp_path):
    """With the occupancy-flow heads the figure gets three more rows of panels: occluded
    occupancy, predicted flow (x occupancy) and ground-truth flow."""
    dataset = None
    heights = {}
    for heads in (False, True):
        torch.manual_seed(0)
        preset = get_preset("tiny", occ_flow_head=heads, occ_occluded_head=heads)
        model = build_model(preset).eval()
        if dataset is None:
            dataset = ScenarioDataset([shared_data / "womd" / "scenario" / "womd_scenario_input.tfrecord"], preset.data)
        batch = collate([dataset[0]])
        prediction = predict(model, batch, preset.data)
        assert (prediction.flow is not None) == heads and (prediction.occluded_occupancy is not None) == heads
        png = render_prediction(
            batch, prediction, tmp_path / f"pred_{heads}.png", occupancy_frames=preset.data.occupancy_frames
        )
        assert _not_blank(png)
        heights[heads] = mpimg.imread(png).shape[0]
    # 3 frames fit one row of panels; four kinds of panel rows at 2.4 in each, 90 dpi (without
    # the heads the figure keeps its 7 in minimum).
    assert heights[False] == 630 and heights[True] == round(4 * 2.4 * 90)
