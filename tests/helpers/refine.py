"""Shared scenes for the refinement tests and benchmarks (small, fast, deterministic)."""

from __future__ import annotations

from dataclasses import fields

import torch

from hpp.refine import RefineContext, refine_plan

#: Keys of a scene dict that are RefineContext fields (the rest go to refine_plan).
CONTEXT_FIELDS = {f.name for f in fields(RefineContext)}


def straight_scene(
    B: int = 1,
    T: int = 30,
    dt: float = 0.1,
    ego_speed: float = 10.0,
    lead_x0: float = 12.0,
    lead_speed: float = 4.0,
    lead_y: float = 0.4,
    num_agents: int = 3,
    num_modes: int = 6,
    route_points: int = 80,
    dtype=torch.float32,
) -> dict:
    """A straight road along +x: the ego plan drives on at ``ego_speed`` through a slower
    predicted vehicle ahead in the lane (agent 1); agent 2 is far away. Returns refine_plan
    keyword arguments."""
    t = torch.arange(1, T + 1, dtype=dtype) * dt
    plan = torch.stack((ego_speed * t, torch.zeros_like(t)), -1)[None].repeat(B, 1, 1)
    pred = torch.zeros(B, num_agents, num_modes, T, 2, dtype=dtype)
    pred[:, 0, :, :, 0] = ego_speed * t  # the ego's own prediction
    pred[:, 1, :, :, 0] = lead_x0 + lead_speed * t
    pred[:, 1, :, :, 1] = lead_y
    pred[:, 2:, :, :, 0] = -60.0
    scores = torch.full((B, num_agents, num_modes), 1.0 / num_modes, dtype=dtype)
    agent_valid = torch.ones(B, num_agents, dtype=torch.bool)
    rx = torch.arange(route_points, dtype=dtype) - 10.0
    route = torch.zeros(B, route_points, 5, dtype=dtype)
    route[..., 0] = rx
    route[..., 4] = rx
    route_valid = torch.ones(B, route_points, dtype=torch.bool)
    ego_status = torch.tensor([[ego_speed, 0.0, ego_speed, 0.0, 0.0]], dtype=dtype).repeat(B, 1)
    return dict(
        plan=plan,
        predictions=pred,
        scores=scores,
        agent_valid=agent_valid,
        route=route,
        route_valid=route_valid,
        route_speed_limit=torch.full((B, route_points), ego_speed, dtype=dtype),
        ego_status=ego_status,
    )


def scene_context(scene: dict) -> RefineContext:
    """The :class:`RefineContext` of a scene dict (its context keys)."""
    return RefineContext(**{k: v for k, v in scene.items() if k in CONTEXT_FIELDS})


def refine_scene(scene: dict, **kwargs):
    """``refine_plan`` of a scene dict; ``kwargs`` may replace or add scene tensors (context
    fields) and pass refine_plan's own arguments (cfg, grid, weights, counter)."""
    values = {**scene, **kwargs}
    plan = values.pop("plan")
    context = scene_context(values)
    rest = {k: v for k, v in values.items() if k not in CONTEXT_FIELDS}
    return refine_plan(plan, context, **rest)


def min_distance_to_agent(plan: torch.Tensor, predictions: torch.Tensor, agent: int = 1) -> torch.Tensor:
    """``(B,)`` smallest same-step distance between the plan and any mode of ``agent``."""
    T = plan.shape[1]
    modes = predictions[:, agent, :, :T]  # (B, M, T, 2)
    d = (plan[:, None, :, :2] - modes).norm(dim=-1)
    return d.flatten(1).min(dim=1).values
