"""One change per row (study protocol v2): what each row of a study changes, by name, checked.

Every row of a study has *effective settings*: the :class:`~hpp.model.config.ModelConfig`
fields it is trained with (preset + ablation + overrides, ``model.<field>``), the
:class:`~hpp.losses.hpp_loss.LossConfig` fields (``loss.<field>``; an ablation's
``collision_loss=False`` is ``loss.collision_weight = 0``, as the trainer applies it) and how
its plan is refined (``refine``: a guidance of :data:`hpp.refine.config.GUIDANCE`, or
``"raw"`` for no refinement). A guidance row has its base variant's settings with another
``refine``. The seed is not a setting (every row has the same seeds).

A row names its change (``changes:``, a key of :data:`CHANGES`) and the row it is compared with
(``against:``, default the reference row); :func:`check_one_change` requires that the two rows'
settings differ in exactly the settings of that change, with exactly its values. A
:class:`Change` is one named switch group: one design of the paper (a paper row that removes two
of its switches at once, as Table 9 row 3, is one change: the paper's row), one of our additions,
or one guidance. The baselines of Table 6 (Vanilla IL, GameFormer-style) are other methods, not
ablations; they change several switches and say so (``baseline=True``, with why), which is
the documented exception.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Mapping

from hpp.errors import StudyError

# The functions below take a hpp.study.config.StudyConfig (``study``); config imports this
# module to check a study, so it is not imported here (no import cycle).
StudyConfig = Any

#: ModelConfig fields that are not network settings: Table 11's switches, which the study reads
#: from the row (its loss and its ``guidance``), not from the model config.
_NOT_NETWORK = ("collision_loss", "guide_occupancy", "guide_motion")


@dataclass(frozen=True)
class Change:
    """A named switch group.

    Attributes:
        description: what the row changes, in the words its table row prints.
        settings: ``{"model.<field>" | "loss.<field>" | "refine": value}``, the values in the
            changed row (the row it is compared with has the others).
        baseline: several switches that together make another method (Table 6's baselines),
            not one ablated design: the documented exception to one change per row.
        why: for a baseline, why it takes several switches.
    """

    description: str
    settings: Mapping[str, Any]
    baseline: bool = False
    why: str = ""


_PRIORS = {"model.occ_trajectory_prior": False, "model.occ_mask_prior": False, "model.occ_flow_prior": False}

#: Every change a row may name (``changes:`` in a study file).
CHANGES: dict[str, Change] = {
    "vanilla-il": Change(
        "plain imitation planner (no GTFormer ego query, no interaction or occupancy attention), "
        "trained by imitation only, raw plan (no refinement)",
        {
            "model.planner_imitation": True,
            "loss.imitation_weight": 0.0,
            "loss.collision_weight": 0.0,
            "loss.occupancy_weight": 0.0,
            "loss.mask_weight": 0.0,
            "refine": "raw",
        },
        baseline=True,
        why="Table 6's Vanilla IL is another method (an imitation planner that ignores predictions), "
        "not an ablated design: its planner, its only training signal (the plan's imitation loss) and "
        "its unrefined plan are what 'plain imitation learning' means",
    ),
    "gameformer-style": Change(
        "no occupancy anywhere (no Mode2Occ in GTFormer or the planner, occupancy and mask losses off), "
        "refined with the marginal modes",
        {
            "model.gt_mode2occ": False,
            "model.planner_occ": False,
            "loss.occupancy_weight": 0.0,
            "loss.mask_weight": 0.0,
            "refine": "modes",
        },
        baseline=True,
        why="Table 6's GameFormer is prediction-integrated planning without occupancy: removing "
        "occupancy means removing every reader of it, its training and its guidance",
    ),
    "T9-3": Change(
        "MS-OccFormer w/o motion fusion and agent-conditioned occupancy (the paper's row 3; our priors on)",
        {"model.occ_motion_fusion": False, "model.occ_agent_conditioned": False},
    ),
    "occupancy-priors": Change(
        "our occupancy priors off (trajectory, mask and flow priors; not a paper row)",
        dict(_PRIORS),
    ),
    "T9-6": Change(
        "GTFormer w/o GT-reasoning and Mode2Occ (the paper's row 6)",
        {"model.gt_reasoning": False, "model.gt_mode2occ": False},
    ),
    "T9-9": Change(
        "Ego Planner w/o motion and occupancy interactions (the paper's row 9)",
        {"model.planner_motion": False, "model.planner_occ": False},
    ),
    "T10-global": Change("MS-OccFormer w/o global integration", {"model.occ_global_integration": False}),
    "T10-local": Change("MS-OccFormer w/o local integration (SW-MCA)", {"model.occ_local_integration": False}),
    "T10-mask": Change("MS-OccFormer w/o the attention masks M_t", {"model.occ_attention_mask": False}),
    "no-L_col": Change("trained without L_col", {"loss.collision_weight": 0.0}),
    "guidance-occupancy": Change("refined with occupancy guidance only", {"refine": "occupancy"}),
    "guidance-occupancy-most-likely": Change(
        "refined with occupancy + most-likely motion guidance", {"refine": "occupancy_most_likely"}
    ),
    "guidance-modes": Change("refined with full-motion guidance only", {"refine": "modes"}),
    "guidance-most-likely": Change("refined with most-likely motion guidance only", {"refine": "most_likely"}),
    "guidance-none": Change("refined without prediction guidance (rule and comfort costs only)", {"refine": "none"}),
}


@dataclass(frozen=True)
class RowSettings:
    """Effective settings of one row (see the module docstring), flat: ``{"model.x": ...,
    "loss.y": ..., "refine": ...}``."""

    values: Mapping[str, Any] = field(default_factory=dict)

    def diff(self, other: "RowSettings") -> dict[str, tuple[Any, Any]]:
        """``{key: (other's value, this row's value)}`` where they differ."""
        keys = sorted(set(self.values) | set(other.values))
        return {
            k: (other.values.get(k), self.values.get(k))
            for k in keys
            if not _same(self.values.get(k), other.values.get(k))
        }


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return float(a) == float(b)
    return a == b


def variant_settings(study: StudyConfig, variant) -> RowSettings:
    """The effective settings of a trained variant (what :func:`hpp.study.training.train_config`
    trains and the evaluation refines)."""
    from hpp.losses.hpp_loss import LossConfig
    from hpp.model.config import get_model_config

    overrides = {**study.model_overrides, **variant.model_overrides}
    try:
        model = get_model_config(study.preset, ablation=variant.ablation, **overrides)
        loss = LossConfig(**dict(variant.loss))
    except (KeyError, TypeError, ValueError) as error:
        raise StudyError(f"variant {variant.name!r}: {error}") from None
    values: dict[str, Any] = {f"model.{k}": v for k, v in asdict(model).items() if k not in _NOT_NETWORK}
    values.update({f"loss.{k}": v for k, v in asdict(loss).items()})
    if not model.collision_loss:  # as hpp.train applies an ablation's collision_loss=False
        values["loss.collision_weight"] = 0.0
    values["refine"] = "raw" if variant.guidance is None else variant.guidance
    return RowSettings(values)


def row_settings(study: StudyConfig, name: str) -> RowSettings:
    """The effective settings of the row ``name`` (a variant or a guidance row)."""
    for v in study.variants:
        if v.name == name:
            return variant_settings(study, v)
    for g in study.guidance_rows:
        if g.name == name:
            base = next(v for v in study.variants if v.name == (g.variant or study.reference_variant.name))
            return RowSettings({**variant_settings(study, base).values, "refine": g.guidance})
    raise StudyError(f"no row {name!r}")


def check_one_change(study: StudyConfig) -> dict[str, dict]:
    """Check every row that names its change (all non-reference rows when
    ``study.require_one_change``): its settings differ from its ``against`` row's in exactly
    that change's settings, with its values. Returns ``{row: {"change", "against",
    "description", "baseline", "diff"}}``; raises a :class:`StudyError` naming the row and the
    settings that differ otherwise."""
    reference = study.reference_variant.name
    rows = [(v.name, v.changes, v.against) for v in study.variants] + [
        (g.name, g.changes, g.against) for g in study.guidance_rows
    ]
    names = {name for name, _, _ in rows}
    out = {}
    for name, change, against in rows:
        if name == reference and not change:
            continue
        if not change:
            if study.require_one_change:
                raise StudyError(
                    f"row {name!r} does not say what it changes (changes: one of {sorted(CHANGES)}); "
                    "the study requires one change per row"
                )
            continue
        if change not in CHANGES:
            raise StudyError(f"row {name!r}: unknown change {change!r}; choose one of {sorted(CHANGES)}")
        against = against or reference
        if against not in names:
            raise StudyError(f"row {name!r}: against {against!r} is not a row of the study")
        if against == name:
            raise StudyError(f"row {name!r} is compared against itself")
        spec = CHANGES[change]
        diff = row_settings(study, name).diff(row_settings(study, against))
        expected = dict(spec.settings)
        extra = sorted(set(diff) - set(expected))
        missing = sorted(set(expected) - set(diff))
        wrong = sorted(k for k in set(expected) & set(diff) if not _same(diff[k][1], expected[k]))
        if extra or missing or wrong:
            parts = []
            if extra:
                parts.append("also changes " + ", ".join(f"{k} ({diff[k][0]!r} -> {diff[k][1]!r})" for k in extra))
            if missing:
                parts.append("does not change " + ", ".join(f"{k} (wants {expected[k]!r})" for k in missing))
            if wrong:
                parts.append("sets " + ", ".join(f"{k} to {diff[k][1]!r}, not {expected[k]!r}" for k in wrong))
            raise StudyError(f"row {name!r} against {against!r} is not the one change {change!r}: " + "; ".join(parts))
        out[name] = {
            "change": change,
            "against": against,
            "description": spec.description,
            "baseline": spec.baseline,
            "diff": {k: list(v) for k, v in diff.items()},
        }
    return out
