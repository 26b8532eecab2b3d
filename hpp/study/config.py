"""Study files: the variants, guidance rows, claims and settings of an ablation study.

:func:`load_study` reads a YAML (PyYAML: Lightning, which training needs, depends on it) or
JSON file into a :class:`StudyConfig` and checks every name in it (:func:`validate_study`), so
that a typo fails before hours of training, not after, and (protocol v2) that every row is the
one change it names (:func:`hpp.study.changes.check_one_change`). ``benchmarks/study_v2.yaml``
is the shipped study, ``benchmarks/study_default.yaml`` the v1 one.

A damaged or hand-edited file fails with a :class:`~hpp.errors.StudyError` naming the file and
the field (issue 29, fuzzed by :mod:`hpp.data.fuzz`): every field is checked against its
annotation (and the network / loss overrides against :class:`~hpp.model.config.ModelConfig` /
:class:`~hpp.losses.hpp_loss.LossConfig`'s) before it is used, counts and rates against their
ranges, and the parsed file against :data:`MAX_STUDY_NODES` / :data:`MAX_STUDY_DEPTH` (a YAML
alias bomb or a deeply nested file is refused before anything walks it).
"""

from __future__ import annotations

import collections.abc
import json
import math
import os
import re
import types
import typing
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any, Mapping

from hpp.errors import StudyError
from hpp.study.metrics import metric_spec

#: The paper tables a study writes (one ``study_<key>.md`` each).
TABLE_KEYS = ("table6", "table7", "table9", "table10", "table11")
#: ``TrainConfig`` fields a study may set for all its runs. The others are the study's own
#: (preset, seed, ablation, model_overrides, loss) or fixed by the protocol (epochs: the step
#: budget ends every run; early_stop_patience: none, the same budget for everyone).
SHARED_TRAIN_FIELDS = (
    "batch_size",
    "lr",
    "weight_decay",
    "grad_clip",
    "warmup_epochs",
    "min_lr_ratio",
    "num_workers",
    "checkpoint_every_n_steps",
    "train_batches_per_epoch",
    "anchor_samples",
    "every_agent_ego",
    "train_sample_stride",
    "mirror",
)
#: Their types (:class:`hpp.train.TrainConfig`'s annotations; importing it takes Lightning).
SHARED_TRAIN_TYPES: dict[str, Any] = {
    "batch_size": int,
    "lr": float,
    "weight_decay": float,
    "grad_clip": float,
    "warmup_epochs": int,
    "min_lr_ratio": float,
    "num_workers": int,
    "checkpoint_every_n_steps": int,
    "train_batches_per_epoch": int | None,
    "anchor_samples": int,
    "every_agent_ego": bool,
    "train_sample_stride": int | None,
    "mirror": bool,
}
REFERENCE_BASELINE = "Constant velocity"
#: Most values (every mapping entry and list item counted, aliases as often as they are used)
#: and deepest nesting a study file may hold; the shipped one holds ~400 values, 4 deep.
MAX_STUDY_NODES = 100_000
MAX_STUDY_DEPTH = 32
#: Largest study file read (the shipped one is ~12 KB).
MAX_STUDY_BYTES = 1 << 20


@dataclass(frozen=True)
class Variant:
    """One trained row of the study.

    Attributes:
        name: row name (unique; tables and claims use it).
        paper: the paper's row it stands for, e.g. ``"Table 9 ID 3"``.
        ablation: a row of :data:`hpp.model.config.ABLATIONS` (``None``: full HPP); the
            ``T11-*`` rows also switch L_col off in training (``collision_loss``).
        model_overrides: :class:`~hpp.model.config.ModelConfig` fields to replace.
        loss: :class:`~hpp.losses.hpp_loss.LossConfig` fields to replace (e.g.
            ``collision_weight: 0``). A variant with ``occupancy_weight: 0`` never trains its
            occupancy output, so its occupancy metrics are left out (``n/a``).
        guidance: refinement guidance of its refined plan
            (:meth:`hpp.refine.config.RefineConfig.for_guidance`: both, occupancy_most_likely,
            occupancy, modes, most_likely, none); ``None`` (YAML ``null``): no refinement, the
            row has only its raw network plan (open loop and closed loop; Vanilla IL).
        seeds: training seeds (``None``: the study's ``seeds``); one run per seed; the row's
            values are pooled over them (:mod:`hpp.study.stats`).
        tables: the tables it appears in besides ``table7`` (every trained row drives in closed
            loop): ``table6``, ``table9``, ``table10``, ``table11``. The reference variant is
            in all.
        note: one line for the tables (what the variant is).
        changes: the one thing the row changes, a key of :data:`hpp.study.changes.CHANGES`
            (checked against its settings: :func:`hpp.study.changes.check_one_change`); its
            description is printed in the row.
        against: the row that one change is taken from (default: the reference variant).
    """

    name: str
    paper: str = ""
    ablation: str | None = None
    model_overrides: Mapping[str, Any] = field(default_factory=dict)
    loss: Mapping[str, Any] = field(default_factory=dict)
    guidance: str | None = "both"
    seeds: tuple[int, ...] | None = None
    tables: tuple[str, ...] = ()
    note: str = ""
    changes: str = ""
    against: str | None = None

    @property
    def occupancy_trained(self) -> bool:
        return float(self.loss.get("occupancy_weight", 1.0)) != 0.0

    @property
    def motion_trained(self) -> bool:
        """Whether GTFormer's predictions are trained (L_IL on): a variant without it has no
        motion metrics (``n/a``)."""
        return float(self.loss.get("imitation_weight", 1.0)) != 0.0


@dataclass(frozen=True)
class GuidanceRow:
    """A Table 11 row at inference: another refinement guidance on a trained variant's models
    (no retraining), evaluated on every seed of that variant.

    Attributes:
        name: row name. guidance: as :attr:`Variant.guidance` (not ``None``). paper: the
            paper's row.
        variant: whose models (default: the study's reference variant).
        changes, against: as :class:`Variant`'s.
    """

    name: str
    guidance: str
    paper: str = ""
    variant: str | None = None
    changes: str = ""
    against: str | None = None


@dataclass(frozen=True)
class Claim:
    """A claim of the paper that the study checks: ``row`` should be *worse* than
    ``reference`` on ``metric`` (which direction is worse: :class:`hpp.study.metrics.MetricSpec`).

    Attributes:
        statement: plain words, e.g. "occupancy guidance lowers collisions".
        paper: where the paper says so, e.g. "Table 11 rows 0 vs 4".
        table: the study table it is printed under (one of :data:`TABLE_KEYS`).
        row, reference: row names (variants, guidance rows; pooled over their common seeds).
        metric: a metric key (:func:`metric_spec`), e.g. ``refined.collision``.
    """

    statement: str
    paper: str
    table: str
    row: str
    reference: str
    metric: str


@dataclass(frozen=True)
class EvalSettings:
    """How every run is evaluated.

    Attributes:
        max_eval_samples: cap on the open-loop val samples (evenly spaced over the split);
            ``None``: all of them.
        batch_size: open-loop batch size.
        closed_loop_scenarios: cap on the closed-loop val scenarios (the first ones in file
            order that can be driven); ``None``: all; 0: no closed loop.
        closed_loop_max_steps: cap on the simulated steps per scenario (``None``: to the end of
            the log).
        replan_hz: closed-loop replanning rate (paper: 2 Hz).
        closed_loop_plans: which plans drive in closed loop: ``"refined"`` (each row's
            guidance; the paper's "optim." rows) and/or ``"raw"`` (the network plan).
        bootstrap_resamples: scenario resamples per interval (also the resolution of the
            claims' p-values: the smallest is ``2 / (R + 1)``, see :mod:`hpp.study.stats`).
        confidence: interval coverage; ``1 - confidence`` is the family-wise error of the
            Holm-corrected claims.
    """

    max_eval_samples: int | None = None
    batch_size: int = 8
    closed_loop_scenarios: int | None = None
    closed_loop_max_steps: int | None = None
    replan_hz: float = 2.0
    closed_loop_plans: tuple[str, ...] = ("refined",)
    bootstrap_resamples: int = 2000
    confidence: float = 0.95


@dataclass(frozen=True)
class StudyConfig:
    """A whole study (see the module docstring and ``benchmarks/study_default.yaml``).

    Attributes:
        name: study name (printed in the tables).
        preset: preset of every run (:func:`hpp.presets.get_preset`).
        steps: optimiser steps of every run (the budget).
        data: scenario files / directories; training uses their train split, evaluation the
            val split (:func:`hpp.data.dataset.split_of`).
        seeds: default training seeds of a variant.
        reference: the full-HPP variant every difference is taken to (default: the first).
        train: shared :class:`~hpp.train.TrainConfig` fields (:data:`SHARED_TRAIN_FIELDS`).
        model_overrides: :class:`~hpp.model.config.ModelConfig` fields replaced in every run
            (a variant's own ``model_overrides`` win), e.g. ``{dropout: 0.0}``.
        max_train_samples, max_val_samples: caps on the training / validation samples (smoke
            runs and tests; ``None``: all).
        val_batches: validation batches per validation during training (the loss curve only:
            the evaluated weights are the last ones).
        eval: :class:`EvalSettings`.
        variants, guidance_rows, claims: the rows and the paper's claims.
        budget_note: free text about the total budget (printed with the plan).
        require_one_change: every row but the reference must name its one change
            (:attr:`Variant.changes`; protocol v2, ``benchmarks/study_v2.yaml``).
    """

    name: str
    preset: str
    steps: int
    data: tuple[str, ...]
    variants: tuple[Variant, ...]
    seeds: tuple[int, ...] = (0,)
    reference: str | None = None
    train: Mapping[str, Any] = field(default_factory=dict)
    model_overrides: Mapping[str, Any] = field(default_factory=dict)
    max_train_samples: int | None = None
    max_val_samples: int | None = None
    val_batches: int = 10
    eval: EvalSettings = field(default_factory=EvalSettings)
    guidance_rows: tuple[GuidanceRow, ...] = ()
    claims: tuple[Claim, ...] = ()
    budget_note: str = ""
    require_one_change: bool = False

    @property
    def reference_variant(self) -> Variant:
        name = self.reference or self.variants[0].name
        return next(v for v in self.variants if v.name == name)

    def seeds_of(self, variant: Variant) -> tuple[int, ...]:
        return tuple(variant.seeds) if variant.seeds is not None else tuple(self.seeds)

    def runs(self) -> list["Run"]:
        """Every (variant, seed) to train, in file order."""
        out = []
        for v in self.variants:
            seeds = self.seeds_of(v)
            for s in seeds:
                label = v.name if len(seeds) == 1 else f"{v.name} (seed {s})"
                out.append(Run(id=f"{_slug(v.name)}_s{s}", row=label, variant=v, seed=s))
        return out

    def total_steps(self) -> int:
        return self.steps * len(self.runs())

    def base_variant(self, row: "GuidanceRow") -> Variant:
        """The variant whose models a guidance row re-runs (default: the reference)."""
        name = row.variant or self.reference_variant.name
        return next(v for v in self.variants if v.name == name)

    def base_run(self, row: "GuidanceRow") -> "Run":
        """The first seed's run of a guidance row's variant."""
        return self.runs_of(self.base_variant(row).name)[0]

    def runs_of(self, variant: str) -> list["Run"]:
        """The runs (one per seed) of a variant."""
        return [r for r in self.runs() if r.variant.name == variant]

    def guidances_of(self, run: "Run") -> list[str]:
        """The refinement guidances evaluated on a run: its variant's (none without
        refinement), then those of the guidance rows on its variant (each once, in file order;
        every seed of the variant gets them)."""
        own = [] if run.variant.guidance is None else [run.variant.guidance]
        rows = [g.guidance for g in self.guidance_rows if self.base_variant(g).name == run.variant.name]
        return list(dict.fromkeys(own + rows))


@dataclass(frozen=True)
class Run:
    """One training run: ``id`` names its directory, ``row`` its table row."""

    id: str
    row: str
    variant: Variant
    seed: int


def _slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-") or "variant"


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _conforms(value: Any, tp: Any) -> bool:
    """Whether ``value`` (parsed YAML / JSON, with lists for tuples) has the annotated type ``tp``
    (the types the study, model and loss configs use: scalars, ``X | None``, ``tuple[X, ...]``,
    ``Mapping[str, X]``, dataclasses)."""
    if tp is Any:
        return True
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        return any(_conforms(value, a) for a in args)
    if tp is type(None):
        return value is None
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if tp is float:  # an int too, if a float can hold it
        return isinstance(value, float) or (
            isinstance(value, int) and not isinstance(value, bool) and value.bit_length() <= 1023
        )
    if tp is str:
        return isinstance(value, str)
    if origin is tuple:
        if not isinstance(value, (tuple, list)):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_conforms(v, args[0]) for v in value)
        return len(args) == len(value) and all(_conforms(v, a) for v, a in zip(value, args))
    if origin in (collections.abc.Mapping, dict) or tp in (dict, Mapping):
        if not isinstance(value, Mapping):
            return False
        key_tp, value_tp = args if args else (Any, Any)
        return all(_conforms(k, key_tp) and _conforms(v, value_tp) for k, v in value.items())
    if isinstance(tp, type):
        return isinstance(value, tp)
    return True  # an annotation this checker does not know: left to the dataclass


def check_types(values: Mapping[str, Any], hints: Mapping[str, Any], where: str) -> None:
    """A :class:`StudyError` naming the first entry of ``values`` whose value does not have its
    type in ``hints`` (names without a hint are left to the caller)."""
    for name, value in values.items():
        tp = hints.get(name)
        if tp is not None and not _conforms(value, tp):
            raise StudyError(f"{where}.{name}: expected {_type_name(tp)}, got a {type(value).__name__}")


def _short(value: Any) -> str:
    """``value`` in a few characters (a 5,000-digit integer has no repr in Python 3.11)."""
    if isinstance(value, int) and value.bit_length() > 64:
        return f"an integer of {value.bit_length()} bits"
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _build(cls, values: Mapping[str, Any], where: str):
    """``cls(**values)`` with a clear error for unknown or missing fields and wrong types."""
    if not isinstance(values, Mapping):
        raise StudyError(f"{where}: expected a mapping, got {type(values).__name__}")
    names = {f.name for f in fields(cls)}
    unknown = sorted((str(k) for k in set(values) - names), key=str)
    if unknown:
        raise StudyError(f"{where}: unknown field(s) {unknown}; allowed: {sorted(names)}")
    hints = {k: v for k, v in _hints(cls).items() if not (isinstance(v, type) and is_dataclass(v))}
    check_types(values, hints, where)
    try:
        return cls(**values)
    except TypeError as error:
        raise StudyError(f"{where}: {error}") from None


def _as_tuple(value: Any) -> Any:
    """A list as a tuple; anything else as it is (for the type check to judge)."""
    return tuple(value) if isinstance(value, list) else value


def _check_size(values: Any, max_nodes: int = MAX_STUDY_NODES, max_depth: int = MAX_STUDY_DEPTH) -> None:
    """Refuse a parsed file with more than ``max_nodes`` values or nesting deeper than
    ``max_depth`` (shared YAML aliases counted at every use: a bomb stops at the bound)."""
    count, stack = 0, [(values, 0)]
    while stack:
        node, depth = stack.pop()
        count += 1
        if count > max_nodes:
            raise StudyError(f"more than {max_nodes} values (a YAML alias bomb?)")
        if depth > max_depth:
            raise StudyError(f"nested deeper than {max_depth} levels")
        if isinstance(node, Mapping):
            stack.extend((v, depth + 1) for v in node.values())
        elif isinstance(node, (list, tuple)):
            stack.extend((v, depth + 1) for v in node)


def study_from_dict(values: Mapping[str, Any]) -> StudyConfig:
    """A :class:`StudyConfig` from the parsed study file, checked (:func:`validate_study`)."""
    if not isinstance(values, Mapping):
        raise StudyError(
            f"a study file holds a mapping (name, preset, steps, data, variants, ...), not a {type(values).__name__}"
        )
    _check_size(values)
    values = dict(values)
    for section in ("variants", "guidance_rows", "claims"):
        items = values.get(section) or []
        if not isinstance(items, list) or not all(isinstance(x, Mapping) for x in items):
            raise StudyError(f"{section}: expected a list of mappings")
    if not isinstance(values.get("eval") or {}, Mapping):
        raise StudyError(f"eval: expected a mapping, got {type(values['eval']).__name__}")
    variants = tuple(
        _build(
            Variant,
            {
                **v,
                **({"seeds": _as_tuple(v["seeds"])} if v.get("seeds") is not None else {}),
                "tables": _as_tuple(v.get("tables", ())),
            },
            f"variants[{i}]",
        )
        for i, v in enumerate(values.pop("variants", None) or [])
    )
    guidance = tuple(
        _build(GuidanceRow, g, f"guidance_rows[{i}]") for i, g in enumerate(values.pop("guidance_rows", None) or [])
    )
    claims = tuple(_build(Claim, c, f"claims[{i}]") for i, c in enumerate(values.pop("claims", None) or []))
    settings = dict(values.pop("eval", None) or {})
    if "closed_loop_plans" in settings:
        settings["closed_loop_plans"] = _as_tuple(settings["closed_loop_plans"])
    values["eval"] = _build(EvalSettings, settings, "eval")
    if isinstance(values.get("data"), str):
        values["data"] = [values["data"]]
    values["data"] = _as_tuple(values.get("data") or ())
    if "seeds" in values:
        values["seeds"] = _as_tuple(values["seeds"])
    study = _build(StudyConfig, {**values, "variants": variants, "guidance_rows": guidance, "claims": claims}, "study")
    validate_study(study)
    return study


def _yaml_nesting_problem(text: str) -> str | None:
    """Why ``text`` nests too deeply for PyYAML's recursive parser to be asked (it takes seconds
    to fail on 1,000 nested brackets), from the text alone: flow brackets (outside quotes) more
    than :data:`MAX_STUDY_DEPTH` deep, or more distinct block indentations than that."""
    unquoted = re.sub(r'"(?:[^"\\\n]|\\.)*"|\'(?:[^\'\n]|\'\')*\'|#[^\n]*', "", text)
    depth = deepest = 0
    for match in re.finditer(r"[\[\]{}]", unquoted):
        depth = depth + 1 if match.group() in "[{" else max(0, depth - 1)
        deepest = max(deepest, depth)
    if deepest > MAX_STUDY_DEPTH:
        return f"flow collections nested {deepest} deep, more than {MAX_STUDY_DEPTH}"
    indents = {len(line) - len(line.lstrip(" ")) for line in text.splitlines() if line.strip()}
    if len(indents) > 2 * MAX_STUDY_DEPTH:
        return f"{len(indents)} block indentation levels, more than {2 * MAX_STUDY_DEPTH}"
    return None


def load_study(path: str | os.PathLike) -> StudyConfig:
    """Read a study file: ``.yaml`` / ``.yml`` (PyYAML; Lightning, which training needs, depends
    on it) or ``.json``."""
    path = Path(path)
    if not path.exists():
        raise StudyError(f"study file not found: {path}")
    size = path.stat().st_size
    if size > MAX_STUDY_BYTES:
        raise StudyError(f"{path}: {size} bytes, more than a study file holds ({MAX_STUDY_BYTES})")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as error:
        raise StudyError(f"{path}: not UTF-8 text ({error})") from None
    except OSError as error:
        raise StudyError(f"{path}: cannot be read ({error})") from None
    if path.suffix.lower() in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError:  # pragma: no cover
            raise StudyError(
                f"{path}: reading YAML needs PyYAML (pip install pyyaml), or give the study as JSON"
            ) from None
        too_deep = _yaml_nesting_problem(text)
        if too_deep:
            raise StudyError(f"{path}: not a study file ({too_deep})")
        try:
            # libyaml's parser where PyYAML has it (10x faster; the same safe constructor).
            values = yaml.load(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
        except yaml.YAMLError as error:  # PyYAML's messages span lines: one line here
            raise StudyError(f"{path}: not valid YAML: {' '.join(str(error).split())}") from None
        except RecursionError:
            raise StudyError(f"{path}: not a study file (nested too deeply to parse)") from None
        except ValueError as error:  # e.g. an integer of more digits than Python converts
            raise StudyError(f"{path}: not valid YAML: {error}") from None
    else:
        try:
            values = json.loads(text)
        except ValueError as error:  # JSONDecodeError, or an integer of too many digits
            raise StudyError(f"{path}: not valid JSON: {error}") from None
        except RecursionError:
            raise StudyError(f"{path}: not a study file (nested too deeply to parse)") from None
    try:
        return study_from_dict(values)
    except StudyError as error:
        raise StudyError(f"{path}: {error}") from None


def validate_study(study: StudyConfig) -> None:
    """Every name, switch and metric of the study exists (so a typo fails before hours of
    training, not after)."""
    from hpp.config import DATA_PRESETS
    from hpp.losses.hpp_loss import LossConfig
    from hpp.model.config import ABLATIONS, ModelConfig
    from hpp.refine.config import GUIDANCE

    if study.preset not in DATA_PRESETS:
        raise StudyError(f"unknown preset {study.preset!r:.80}; choose one of {sorted(DATA_PRESETS)}")
    if study.steps <= 0:
        raise StudyError("steps must be positive")
    if not study.data:
        raise StudyError("the study names no data")
    if not study.variants:
        raise StudyError("the study has no variants")
    names = [v.name for v in study.variants] + [g.name for g in study.guidance_rows] + [REFERENCE_BASELINE]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise StudyError(f"row names must be unique: {dupes}")
    ids = [r.id for r in study.runs()]
    if len(set(ids)) != len(ids):
        raise StudyError(f"two variants map to the same run directory: {ids}")
    unknown = sorted((str(k) for k in set(study.train) - set(SHARED_TRAIN_FIELDS)), key=str)
    if unknown:
        raise StudyError(f"train: field(s) {unknown} cannot be shared; allowed: {list(SHARED_TRAIN_FIELDS)}")
    check_types(study.train, SHARED_TRAIN_TYPES, "train")
    every = int(study.train.get("checkpoint_every_n_steps", 50))
    if every <= 0:
        raise StudyError(f"train.checkpoint_every_n_steps must be positive, got {every}")
    if study.steps % every:
        raise StudyError(
            f"steps ({study.steps}) must be a multiple of train.checkpoint_every_n_steps ({every}): "
            "the last step must write the checkpoint that is evaluated"
        )
    model_fields = {f.name for f in fields(ModelConfig)}
    loss_fields = {f.name for f in fields(LossConfig)}
    model_hints, loss_hints = _hints(ModelConfig), _hints(LossConfig)
    bad = sorted((str(k) for k in set(study.model_overrides) - model_fields), key=str)
    if bad:
        raise StudyError(f"model_overrides: unknown ModelConfig field(s) {bad}")
    check_types(study.model_overrides, model_hints, "model_overrides")
    for v in study.variants:
        if v.ablation is not None and v.ablation not in ABLATIONS:
            raise StudyError(f"variant {v.name!r}: unknown ablation {v.ablation!r}; choose one of {sorted(ABLATIONS)}")
        bad = sorted((str(k) for k in set(v.model_overrides) - model_fields), key=str)
        if bad:
            raise StudyError(f"variant {v.name!r}: unknown ModelConfig field(s) {bad}")
        check_types(v.model_overrides, model_hints, f"variant {v.name!r}: model_overrides")
        bad = sorted((str(k) for k in set(v.loss) - loss_fields), key=str)
        if bad:
            raise StudyError(f"variant {v.name!r}: unknown LossConfig field(s) {bad}")
        check_types(v.loss, loss_hints, f"variant {v.name!r}: loss")
        if v.guidance is not None and v.guidance not in GUIDANCE:
            raise StudyError(
                f"variant {v.name!r}: guidance must be one of {list(GUIDANCE)} or null (no refinement), "
                f"got {v.guidance!r}"
            )
        bad = sorted(set(v.tables) - set(TABLE_KEYS))
        if bad:
            raise StudyError(f"variant {v.name!r}: unknown table(s) {bad}; choose from {list(TABLE_KEYS)}")
        if not study.seeds_of(v):
            raise StudyError(f"variant {v.name!r} has no seed")
    if study.reference is not None and study.reference not in {v.name for v in study.variants}:
        raise StudyError(f"reference {study.reference!r} is not a variant")
    variant_names = {v.name for v in study.variants}
    for g in study.guidance_rows:
        if g.guidance not in GUIDANCE:
            raise StudyError(f"guidance row {g.name!r}: guidance must be one of {list(GUIDANCE)}")
        if g.variant is not None and g.variant not in variant_names:
            raise StudyError(f"guidance row {g.name!r}: variant {g.variant!r} is not in the study")
    bad = sorted(set(study.eval.closed_loop_plans) - {"raw", "refined"})
    if bad:
        raise StudyError(f"eval.closed_loop_plans: {bad}; choose raw and/or refined")
    rows = set(names)
    for c in study.claims:
        for name in (c.row, c.reference):
            if name not in rows:
                raise StudyError(f"claim {c.statement!r}: no row {name!r}")
        if c.table not in TABLE_KEYS:
            raise StudyError(f"claim {c.statement!r}: unknown table {c.table!r}")
        metric_spec(c.metric)  # raises on an unknown metric
    _check_ranges(study)
    from hpp.study.changes import check_one_change

    check_one_change(study)


def _check_ranges(study: StudyConfig) -> None:
    """Counts, sizes and rates within what a run can use (a typo or a damaged file that asks for
    1e30 steps or bootstrap resamples fails here, not hours later)."""
    limit = 10**9
    ev = study.eval
    checks = [
        ("steps", study.steps, 1, limit),
        ("val_batches", study.val_batches, 0, limit),
        ("eval.batch_size", ev.batch_size, 1, 1 << 16),
        ("eval.bootstrap_resamples", ev.bootstrap_resamples, 1, 10**7),
        ("max_train_samples", study.max_train_samples, 1, limit),
        ("max_val_samples", study.max_val_samples, 1, limit),
        ("eval.max_eval_samples", ev.max_eval_samples, 1, limit),
        ("eval.closed_loop_scenarios", ev.closed_loop_scenarios, 0, limit),
        ("eval.closed_loop_max_steps", ev.closed_loop_max_steps, 1, limit),
    ]
    checks += [("seeds", s, 0, 2**32 - 1) for s in study.seeds]
    checks += [(f"variant {v.name!r}: seeds", s, 0, 2**32 - 1) for v in study.variants for s in v.seeds or ()]
    for name, value, low, high in checks:
        if value is not None and not low <= value <= high:
            raise StudyError(f"{name} must be in [{low}, {high}], got {_short(value)}")
    if not (math.isfinite(ev.replan_hz) and 0 < ev.replan_hz <= 100):
        raise StudyError(f"eval.replan_hz must be in (0, 100] Hz, got {ev.replan_hz}")
    if not 0 < ev.confidence < 1:
        raise StudyError(f"eval.confidence must be in (0, 1), got {ev.confidence}")
    for name, (low, high) in _TRAIN_RANGES.items():
        value = study.train.get(name)
        if value is None:
            continue
        if (isinstance(value, float) and not math.isfinite(value)) or not low <= value <= high:
            raise StudyError(f"train.{name} must be in [{low:g}, {high:g}], got {_short(value)}")
    overrides = [("model_overrides", study.model_overrides)]
    for v in study.variants:
        overrides += [
            (f"variant {v.name!r}: model_overrides", v.model_overrides),
            (f"variant {v.name!r}: loss", v.loss),
        ]
    for where, values in overrides:
        for name, value in values.items():
            if isinstance(value, (int, float)) and not isinstance(value, bool) and not abs(value) <= 1e12:
                raise StudyError(f"{where}.{name}: {_short(value)} is not a usable setting (finite, |x| <= 1e12)")


#: Ranges of the numeric shared train fields (a run can use nothing outside them).
_TRAIN_RANGES = {
    "batch_size": (1, 1 << 16),
    "lr": (1e-12, 10.0),
    "weight_decay": (0.0, 1e3),
    "grad_clip": (0.0, 1e12),
    "warmup_epochs": (0, 10**6),
    "min_lr_ratio": (0.0, 1.0),
    "num_workers": (0, 1024),
    "checkpoint_every_n_steps": (1, 10**9),
    "train_batches_per_epoch": (1, 10**9),
    "anchor_samples": (0, 10**9),
    "train_sample_stride": (1, 10**6),
}
