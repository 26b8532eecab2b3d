"""HPPBatch.validate: a real batch passes; a wrong shape, dtype or a NaN is named in the error."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from hpp.config import get_data_config
from hpp.data.batch import FIELD_SPECS, FINITE_FIELDS, HPPBatch, collate
from hpp.data.features import build_sample
from tests.helpers.model import random_batch, real_batch

CFG = get_data_config("tiny")


@pytest.fixture(scope="module")
def batch(shared_data) -> HPPBatch:
    # Through build_sample + collate (which validates), sample 0 with padded agent slots.
    return real_batch(shared_data, CFG, 3, 0)


def test_real_and_random_batches_are_valid(batch):
    assert batch.validate(CFG) is batch
    assert random_batch(CFG, 2, 0).validate(CFG).batch_size == 2
    # Every tensor field has a spec and nothing else does.
    assert set(FIELD_SPECS) == set(batch.tensor_fields())
    assert set(FINITE_FIELDS) <= {n for n, (_, kind) in FIELD_SPECS.items() if kind == "float"}


N_A, T_h, N_M = CFG.num_agents, CFG.history_steps, CFG.num_map_polylines
T_occ, H, W = CFG.num_occupancy_frames, CFG.grid_height, CFG.grid_width


@pytest.mark.parametrize(
    "name, bad, message",
    [
        (
            "map_valid",
            lambda t: t[:, :-1],
            rf"HPPBatch.map_valid: expected shape \(B, N_M\) = \(3, {N_M}\) \(sizes from agent_history, map_points\), "
            rf"got \(3, {N_M - 1}\)",
        ),
        (
            "occ_agents",
            lambda t: t[..., :-1],
            rf"HPPBatch.occ_agents: expected shape \(B, T_occ, H, W, N_A\) = \(3, {T_occ}, {H}, {W}, {N_A}\)",
        ),
        # B comes from the first field: the next one is named.
        (
            "agent_history",
            lambda t: t[:2],
            rf"HPPBatch.agent_history_valid: expected shape \(B, N_A, T_h\) = "
            rf"\(2, {N_A}, {T_h}\)",
        ),
        ("goal", lambda t: t[:, None], r"HPPBatch.goal: expected shape \(B, 2\), got \(3, 1, 2\)"),
        (
            "flow",
            lambda t: t[..., :1],
            rf"HPPBatch.flow: expected shape \(B, T_occ, H, W, 2\) = \(3, {T_occ}, {H}, {W}, 2\)",
        ),
    ],
)
def test_wrong_shape_names_the_field(batch, name, bad, message):
    broken = dataclasses.replace(batch, **{name: bad(getattr(batch, name))})
    with pytest.raises(ValueError, match=message):
        broken.validate()


def test_sizes_are_checked_against_the_preset(batch):
    other = dataclasses.replace(CFG, num_map_polylines=N_M + 1)
    with pytest.raises(
        ValueError,
        match=rf"HPPBatch.map_points: expected shape \(B, N_M, P, 4\) = "
        rf"\(3, {N_M + 1}, .*preset 'tiny'.*got \(3, {N_M}, ",
    ):
        batch.validate(other)


@pytest.mark.parametrize(
    "name, dtype, kind",
    [
        ("agent_valid", torch.float32, "bool"),
        ("agent_type", torch.float32, "int"),
        ("agent_history", torch.int64, "float"),
        ("occ_observed", torch.uint8, "bool"),
    ],
)
def test_wrong_dtype_names_the_field(batch, name, dtype, kind):
    broken = dataclasses.replace(batch, **{name: getattr(batch, name).to(dtype)})
    with pytest.raises(ValueError, match=rf"HPPBatch.{name}: expected a {kind} dtype, got {dtype}"):
        broken.validate()


@pytest.mark.parametrize("name", ["agent_history", "map_points", "goal", "ego_status", "ego_pose"])
def test_nan_or_inf_names_the_field_and_index(batch, name):
    for value in (float("nan"), float("inf")):
        tensor = getattr(batch, name).clone()
        index = (1,) + (0,) * (tensor.dim() - 1)
        tensor[index] = value
        broken = dataclasses.replace(batch, **{name: tensor})
        with pytest.raises(
            ValueError,
            match=rf"HPPBatch.{name}: expected finite values, got {value} "
            rf"at index \({', '.join(map(str, index))}\)",
        ):
            broken.validate()
        broken.validate(finite=False)  # shapes and dtypes alone pass


def test_large_finite_values_pass():
    """The sum overflows to inf; the exact test behind it clears the tensor."""
    big = random_batch(CFG, 2, 0)
    history = big.agent_history.clone()
    history[:, :, :, 0] = 3e38
    dataclasses.replace(big, agent_history=history).validate()


def test_scenario_ids_and_non_tensors(batch):
    with pytest.raises(ValueError, match="scenario_id: expected a list of B = 3 str, got 2"):
        dataclasses.replace(batch, scenario_id=batch.scenario_id[:2]).validate()
    with pytest.raises(ValueError, match="route: expected a tensor, got ndarray"):
        dataclasses.replace(batch, route=batch.route.numpy()).validate()


def test_collate_rejects_a_bad_sample(shared_data):
    from hpp.data.readers import read_scenarionet

    scenario = read_scenarionet(sorted((shared_data / "womd" / "scenarionet").glob("*.pkl"))[0])
    good = build_sample(scenario, scenario.current_index, scenario.sdc_index, CFG)
    bad = dataclasses.replace(good, goal=good.goal.copy())
    bad.goal[0] = float("nan")
    assert collate([good, good]).batch_size == 2
    with pytest.raises(ValueError, match="HPPBatch.goal: expected finite values, got nan at index \\(1, 0\\)"):
        collate([good, bad])
