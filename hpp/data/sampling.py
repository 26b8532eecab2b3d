"""Which (current step, ego track) pairs of a scenario become samples.

With ``s = native_stride(scenario, cfg)`` native steps per subsampled step:

* candidate current steps run from ``(T_h - 1) * s`` (a full history window inside the log) in
  steps of ``cfg.sample_stride * s`` (``sample_stride`` is in subsampled steps: the nuScenes
  preset's 1 means every keyframe, WOMD's 5 every 0.5 s), and need the whole motion horizon
  inside the log: ``c + T_f * s <= T - 1``;
* the ego must be valid at ``c`` and have at least one valid future step within the horizon;
* WOMD 9.1 s scenarios (``current_index`` 10 given by the source, not inferred) always include
  their canonical sample ``(current_index, sdc)`` — even if the rule above would skip it; 20 s
  scenarios (ScenarioNet writes ``current_index`` 0 there) and inferred current indices just use
  the rule;
* ``every_agent_ego`` (training augmentation): at each chosen step, additionally every *vehicle*
  valid at ``c`` with at least half of its ``T_f`` future steps valid (the sdc is always first).

Scenarios with no sample at all (e.g. the three 11-step, history-only files) return ``[]``;
:data:`SAMPLING_COUNTS` counts them per process.
"""

from __future__ import annotations

import collections

import numpy as np

from hpp.config import DataConfig
from hpp.data.features import future_steps_of, native_stride
from hpp.data.scenario import ObjectType, Scenario

#: Per-process counts: ``scenarios``, ``samples``, ``scenarios_without_samples``.
SAMPLING_COUNTS: collections.Counter[str] = collections.Counter()


def _future_valid_count(
    scenario: Scenario, rows: np.ndarray, current_index: int, stride: int, horizon: int
) -> np.ndarray:
    steps = future_steps_of(current_index, stride, horizon)
    steps = steps[steps < scenario.num_steps]
    if not len(steps):
        return np.zeros(len(rows), np.int64)
    return scenario.valid[np.asarray(rows)[:, None], steps[None, :]].sum(axis=1)


def candidate_steps(scenario: Scenario, cfg: DataConfig) -> list[int]:
    """Current steps with a full history window and a full horizon inside the log."""
    stride = native_stride(scenario, cfg)
    first = (cfg.history_steps - 1) * stride
    last = scenario.num_steps - 1 - cfg.future_steps * stride
    return list(range(first, last + 1, max(1, cfg.sample_stride) * stride))


def sample_indices(scenario: Scenario, cfg: DataConfig, every_agent_ego: bool = False) -> list[tuple[int, int]]:
    """``[(current_index, ego_row), ...]`` of a scenario, sorted by step (see the module docstring)."""
    stride = native_stride(scenario, cfg)
    sdc = int(scenario.sdc_index)
    steps = candidate_steps(scenario, cfg)
    canonical = (
        scenario.current_index > 0
        and not scenario.metadata.get("current_time_index_inferred")
        and scenario.dataset in ("waymo", "womd")
    )
    if canonical and scenario.current_index not in steps:
        steps = sorted(steps + [int(scenario.current_index)])
    vehicles = np.flatnonzero(scenario.object_types == ObjectType.VEHICLE)
    out: list[tuple[int, int]] = []
    for c in steps:
        if (
            scenario.valid[sdc, c]
            and _future_valid_count(scenario, np.array([sdc]), c, stride, cfg.future_steps)[0] > 0
        ):
            out.append((c, sdc))
        if every_agent_ego:
            others = vehicles[(vehicles != sdc) & scenario.valid[vehicles, c]]
            if len(others):
                counts = _future_valid_count(scenario, others, c, stride, cfg.future_steps)
                out.extend((c, int(r)) for r in others[counts * 2 >= cfg.future_steps])
    SAMPLING_COUNTS["scenarios"] += 1
    SAMPLING_COUNTS["samples"] += len(out)
    if not out:
        SAMPLING_COUNTS["scenarios_without_samples"] += 1
    return out
