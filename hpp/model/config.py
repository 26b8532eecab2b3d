"""Network hyper-parameters (paper Table 12) and the ablation switches (Tables 9, 10, 11).

:func:`get_model_config` builds a :class:`ModelConfig` for a preset name and its
:class:`~hpp.config.DataConfig` (sizes, horizons and the BEV grid come from the data preset, so
they are never duplicated). Each ablation row of the paper is one entry of :data:`ABLATIONS`,
i.e. one ``dataclasses.replace`` of a config: ``get_model_config(name, data_cfg, ablation="T9-3")``.

Table 9 (nuScenes, "wo." = the design is removed):
    ========  =====================================================================
    T9-1      MS-OccFormer w/o score scaling           ``occ_score_scaling=False``
    T9-2      MS-OccFormer w/o motion fusion           ``occ_motion_fusion=False`` (+ our priors off)
    T9-3      ... w/o motion fusion and AC-Occ.        ``occ_motion_fusion=False,
                                                       occ_agent_conditioned=False`` (+ priors off)
    T9-4      GTFormer w/o score (scaling in eq. 2)    ``gt_score_scaling=False``
    T9-5      GTFormer w/o motion (GT-reasoning)       ``gt_reasoning=False``
    T9-6      GTFormer w/o motion and Occ. (Mode2Occ)  ``gt_reasoning=False, gt_mode2occ=False``
    T9-7      Ego Planner w/o motion interactions      ``planner_motion=False``
    T9-8      Ego Planner w/o occupancy interactions   ``planner_occ=False``
    T9-9      Ego Planner w/o both                     ``planner_motion=False, planner_occ=False``
    ========  =====================================================================
    (The paper's prose swaps the IDs of score scaling / AC-Occ.; we follow the table's columns.)
Table 10: ``T10-global`` (``occ_global_integration=False``), ``T10-local``
(``occ_local_integration=False``), ``T10-mask`` (``occ_attention_mask=False``).
``HPP-ego``: the paper's HPP‡ (ego status {v, psi} in the Ego Planner). ``no-priors``: our
occupancy priors off (``occ_trajectory_prior``, ``occ_mask_prior``, ``occ_flow_prior``; not a
paper row). ``vanilla-il``: Table 6's Vanilla IL network (``planner_imitation``, no L_col).
Table 11 (hybrid-prediction guidance; these switches do not change the network, they are read by
the trainer's loss (``collision_loss`` -> ``LossConfig.collision_weight = 0``) and by the
refinement (``guide_occupancy``, ``guide_motion`` -> :meth:`hpp.refine.config.RefineConfig.for_guidance`)):
``T11-1`` no L_col / no Occ. / no motion, ``T11-2`` L_col only, ``T11-3`` L_col + most-likely,
``T11-4`` L_col + full motion, ``T11-5`` L_col + Occ., ``T11-6`` L_col + Occ. + most-likely;
the default (row 0) is L_col + Occ. + full motion.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any

from hpp.config import DataConfig, get_data_config
from hpp.data.batch import NUM_AGENT_TYPES  # noqa: F401  (re-exported: hpp.model uses it from here)

#: Roadgraph channels appended to the raster history in ``bev_raster``
#: (lane centres, road lines, road edges, crosswalks).
NUM_ROADGRAPH_CHANNELS = 4


def bev_in_channels(data_cfg: DataConfig) -> int:
    """Channel count of ``HPPBatch.bev_raster`` for a data preset: one past-occupancy channel per
    ``raster_history`` offset plus :data:`NUM_ROADGRAPH_CHANNELS`. The single place this is
    computed; the model checks it against the batch at runtime."""
    return len(data_cfg.raster_history) + NUM_ROADGRAPH_CHANNELS


@dataclass(frozen=True)
class ModelConfig:
    """Every hyper-parameter of the HPP network.

    Sizes (copied from the data preset by :func:`get_model_config`):
        name: preset name.
        num_agents: N_A (slot 0 = ego).
        num_map_polylines: N_M.
        points_per_polyline: P.
        history_steps: T_h.
        future_steps: T, predicted motion horizon (steps).
        plan_steps: T_p, planned horizon (steps, <= future_steps).
        occupancy_frames: 1-based future steps of the T_occ occupancy frames.
        grid_height, grid_width: output BEV grid (H, W).
        pixels_per_meter, ego_row, ego_col: BEV grid convention of :mod:`hpp.config`.
        route_points: R.
        dt: seconds per step.
        in_channels: BEV raster channels (:func:`bev_in_channels`).
        flow_interval: steps between an occupancy frame and the origin of its backward flow
            (the data's ``flow_interval``; the flow head's trajectory prior reads it).
        occ_include_ego: whether the ego slot counts in the joint occupancy ``max_A``.
        occ_agent_types: agent types that count in the joint occupancy.
    Table 12 (all benchmarks):
        d_model: D = 256.
        num_heads: h = 8.
        dropout: 0.1.  (Activation: ReLU everywhere.)
        ffn_dim: FFN hidden width (4 D).
        num_modes: M = 6.
        num_levels: K = 3 reasoning levels of GTFormer.
        occ_scales: L = 3 MS-OccFormer integration scales.
        planner_layers: L_p = 3 Ego Planner layers.
    Encoders / budget (not in the paper; our choices):
        encoder_layers: transformer layers over ``[Q_Map; Q_A]``.
        bev_stride: patch size of the BEV stem; Q_B and the finest occupancy decoding live at
            ``H / bev_stride`` (the official code decodes at 1/8 and 1/4; we use 1/4 and
            upsample the logits bilinearly).
        bev_blocks: Swin blocks (alternating W-MSA / SW-MSA) in the raster BEV encoder.
        window: window size of the Swin / SW-MCA attention.
        occ_dims: channel width per occupancy scale, coarsest first (finest kept narrow).
        occ_ffn_ratio: FFN width / channel width in MS-OccFormer.
        mask_lambda: lambda_m = 0.5 of the mask update ``M^l = lambda Up(M^{l-1}) + (1-lambda) M^^l``.
        mask_threshold: 0.3, probability above which an agent is attended (official code).
        mode2occ_points: N_p sampling offsets per reference point in Mode2Occ.
        pe_range_m: spatial period of the slowest sinusoid in the position encodings.
    Ablation switches (True = the paper's full HPP; see the module docstring for the rows):
        occ_score_scaling: Table 9 ID 1. Eq. 2 weights the modes by the softmax scores p^; off:
            max over modes (the official UniAD fusion).
        occ_motion_fusion: Table 9 ID 2 (and 3). Eq. 2's ``+ MLP(PE(y^))`` trajectory term.
        occ_agent_conditioned: Table 9 ID 3. Eq. 3 (O^A = sigma(Q^L_occ . MLP(H_traj)^T), O =
            max_A); off: the joint occupancy is decoded directly from Q^L_occ by a 1x1 conv
            head and there is no per-agent occupancy.
        gt_score_scaling: Table 9 ID 4. Score scaling of eq. 2 in GT-reasoning (off: max over
            modes).
        gt_reasoning: Table 9 ID 5 (and 6). The GT-reasoning cross-attention of levels k >= 1.
        gt_mode2occ: Table 9 ID 6. Mode2Occ in GTFormer levels k >= 1.
        planner_motion: Table 9 ID 7 (and 9). GT-reasoning (marginal interactions) in the Ego
            Planner.
        planner_occ: Table 9 ID 8 (and 9). Mode2Occ (joint interactions) in the Ego Planner.
        planner_imitation: Table 6 / 7 "Vanilla IL" (the paper's imitation-learning baseline,
            not a Table 9 row; default off = the paper's Ego Planner). On: a plain imitation
            planner. Its query is ``MLP([Q_A ego token; H_E])`` from the scene encoder's ego
            token (no GTFormer level-k ego query, so nothing of the game-theoretic reasoning
            reaches the plan), there are no planner layers (no GT-reasoning, Mode2Agent,
            Mode2Map or Mode2Occ: no interaction or occupancy attention; ``planner_motion`` /
            ``planner_occ`` are moot), and the same linear decoder outputs the plan. GTFormer
            and MS-OccFormer still run (their outputs reach nothing of the plan); the study's
            Vanilla IL row also zeroes their losses and L_col (trained by imitation only) and
            scores the raw plan (no refinement).
        occ_global_integration: Table 10 "w/o global integration".
        occ_local_integration: Table 10 "w/o local integration" (SW-MCA stages).
        occ_attention_mask: Table 10 "w/o attn. mask M_t".
        planner_ego_status: ego status s_ego in H_E. Off in plain HPP; on is the paper's HPP‡
            (Table 1's "ego status" variant, the ``HPP-ego`` ablation row). Not a Table 9-11 row.
        ego_status_features: what s_ego holds when on. The paper's HPP‡ uses speed and heading
            {v, psi}: ``("speed", "heading")``, the heading being the direction of the velocity
            in the ego frame (``atan2(vy, vx)``, 0 below 0.5 m/s; the ego's own heading is 0 in
            its frame by construction). Any column of
            :data:`hpp.data.batch.EGO_STATUS_FEATURES` may be named; the acceleration and yaw
            rate are the current-state leakage the paper warns about (checkpoints of network
            version 1 used all five columns).
        h_occ_source: which occupancy the joint features H_occ (Mode2Occ in GTFormer and the Ego
            Planner, Fig. 4b) are built from. ``"joint"`` (default): the predicted joint
            occupancy O^ that the metrics score and the refinement uses (full-resolution
            ``sigmoid(occ_joint_logits)``, with the trajectory prior), max-pooled to the
            decode grid (a coarse cell is occupied if any of its pixels is). ``"decode"``: the
            decode-grid logits before the prior and upsampling (network version 1; they are
            never supervised directly, so far from calibrated: see
            ``docs/results/design/design_measurements.md``).
        occ_trajectory_prior: our addition (not a paper row): the per-agent occupancy logits of
            eq. 3 get a learned-weight prior ``w * log(eps + sum_m p_m N(cell; y_m,t, s_a))`` that
            splats each agent's marginal modes onto the grid, which ties O^A to the marginal
            predictions from the first step on (the paper learns that tie from data alone).
        occ_mask_prior: our addition (not a paper row): the same splat, max-pooled to each
            scale, enters every attention-mask head's logits with a learned weight and offset
            per scale, so the masks M^l start around each agent's predicted positions (the paper
            learns them from q . k alone). Checkpoints made without it load with it off.
        occ_full_resolution: where the per-agent occupancy lives. True (default, the shipped
            checkpoints): O^A of eq. 3 is upsampled to the full ``H x W`` grid with the
            trajectory prior added there, and O = max_A of that; a ``(B, T_occ, H, W, N_A)``
            tensor. False (our variant for large grids, e.g. Waymo's 256 x 256 with 33
            agents): O^A stays at the decode grid ``h x w`` (the trajectory and mask priors
            are the mixture max-pooled to each grid, evaluated separably), and only joint maps
            are built at ``H x W``: O = Up(max_A eq.-3 logits + b) + w log(eps + sum_A
            mixture_A) (the max over agents and the prior's sum swapped, so no per-agent tensor
            at full resolution exists; ``HPPOutput.occ_agent_logits`` is None).
        offset_scale_m: the trajectory and plan decoders output offsets (from the
            constant-velocity extrapolation) in units of this many metres; with Adam this sets
            how fast metre-sized offsets are learned. The flow head's output is in the same unit
            (``offset_scale_m * pixels_per_meter`` cells).
        collision_loss: Table 11 L_col (read by hpp.losses; no effect on the network).
        guide_occupancy: Table 11 "Occ." guidance (read by hpp.refine).
        guide_motion: Table 11 "none" | "most_likely" | "full" (read by hpp.refine).
    Occupancy-flow heads (Waymo occupancy-flow benchmark, paper Table 5; off in every paper
    preset so their checkpoints load and run unchanged):
        occ_occluded_head: occluded occupancy per frame (agents not valid now but present at
            the frame), a linear head on the per-frame finest occupancy features Q^{L,t}_occ,
            upsampled bilinearly to ``H x W``. Occluded agents have no agent slot (they are not
            observed now), so it cannot come from eq. 3.
        occ_flow_head: backward flow (d_col, d_row) in grid cells per frame (Waymo's
            convention: where each occupied cell was ``flow_interval`` steps earlier), an MLP
            on Q^{L,t}_occ upsampled bilinearly, plus (``occ_flow_prior``) the flow the
            marginal modes imply.
        occ_flow_prior: our addition: the flow head's output gets the displacement field of
            the modes, ``sum_{a,m} w_{a,m}(c) d_{a,m,t} / (eps + sum_{a,m} w_{a,m}(c))`` with
            ``w`` the trajectory prior's Gaussian bumps (``p_m N(c; y_{a,m,t}, s_a)``, agents
            that count in O) and ``d`` the mode's backward displacement in cells; the learned
            head is a residual on it (its last layer starts at zero). The weights are detached
            (as the occupancy priors), the displacements are not: the flow loss also trains
            the modes' motion between frames.
    """

    name: str
    num_agents: int
    num_map_polylines: int
    points_per_polyline: int
    history_steps: int
    future_steps: int
    plan_steps: int
    occupancy_frames: tuple[int, ...]
    grid_height: int
    grid_width: int
    pixels_per_meter: float
    ego_row: int
    ego_col: int
    route_points: int
    dt: float
    in_channels: int
    flow_interval: int
    occ_include_ego: bool = False
    occ_agent_types: tuple[int, ...] = (1, 2, 3)
    d_model: int = 256
    num_heads: int = 8
    dropout: float = 0.1
    ffn_dim: int = 1024
    num_modes: int = 6
    num_levels: int = 3
    occ_scales: int = 3
    planner_layers: int = 3
    encoder_layers: int = 3
    bev_stride: int = 4
    bev_blocks: int = 2
    window: int = 8
    occ_dims: tuple[int, ...] = (256, 128, 64)
    occ_ffn_ratio: int = 4
    mask_lambda: float = 0.5
    mask_threshold: float = 0.3
    mode2occ_points: int = 4
    pe_range_m: float = 200.0
    occ_score_scaling: bool = True
    occ_motion_fusion: bool = True
    occ_agent_conditioned: bool = True
    gt_score_scaling: bool = True
    gt_reasoning: bool = True
    gt_mode2occ: bool = True
    planner_motion: bool = True
    planner_occ: bool = True
    planner_imitation: bool = False
    occ_global_integration: bool = True
    occ_local_integration: bool = True
    occ_attention_mask: bool = True
    planner_ego_status: bool = False
    ego_status_features: tuple[str, ...] = ("speed", "heading")
    h_occ_source: str = "joint"
    occ_trajectory_prior: bool = True
    occ_mask_prior: bool = True
    occ_full_resolution: bool = True
    occ_occluded_head: bool = False
    occ_flow_head: bool = False
    occ_flow_prior: bool = True
    offset_scale_m: float = 5.0
    collision_loss: bool = True
    guide_occupancy: bool = True
    guide_motion: str = "full"

    def __post_init__(self):
        if len(self.occ_dims) != self.occ_scales:
            raise ValueError(f"occ_dims {self.occ_dims} must have occ_scales={self.occ_scales} entries")
        if self.guide_motion not in ("none", "most_likely", "full"):
            raise ValueError(f"guide_motion must be none|most_likely|full, got {self.guide_motion!r}")
        if self.h_occ_source not in ("joint", "decode"):
            raise ValueError(f"h_occ_source must be joint|decode, got {self.h_occ_source!r}")
        from hpp.data.batch import EGO_STATUS_FEATURES

        unknown = set(self.ego_status_features) - set(EGO_STATUS_FEATURES) - {"heading"}
        if unknown or not self.ego_status_features:
            raise ValueError(
                f"ego_status_features {self.ego_status_features!r}: choose from {EGO_STATUS_FEATURES + ('heading',)}"
            )
        if self.plan_steps > self.future_steps:
            raise ValueError("plan_steps must be <= future_steps")
        if max(self.occupancy_frames) > self.future_steps:
            raise ValueError("occupancy frames beyond the motion horizon")
        if self.occ_flow_head and min(self.occupancy_frames) < self.flow_interval:
            raise ValueError(
                f"occ_flow_head: the first occupancy frame {min(self.occupancy_frames)} "
                f"has its flow origin before the current step (flow_interval "
                f"{self.flow_interval})"
            )

    @property
    def num_occ_frames(self) -> int:
        return len(self.occupancy_frames)

    @property
    def decode_hw(self) -> tuple[int, int]:
        """Grid size of Q_B / Q_occ and of the finest occupancy scale."""
        return (-(-self.grid_height // self.bev_stride), -(-self.grid_width // self.bev_stride))

    def scale_hw(self, level: int) -> tuple[int, int]:
        """Grid size of occupancy scale ``level`` (0 = coarsest, ``occ_scales - 1`` = finest)."""
        f = 2 ** (self.occ_scales - 1 - level)
        h, w = self.decode_hw
        return (-(-h // f), -(-w // f))

    def with_(self, **changes: Any) -> "ModelConfig":
        return replace(self, **changes)


#: Ablation rows -> config changes (see the module docstring).
ABLATIONS: dict[str, dict[str, Any]] = {
    "T9-0": {},
    "T9-1": {"occ_score_scaling": False},
    # Without motion fusion no trajectory reaches the occupancy: our priors splat the
    # trajectories, so they go too.
    "T9-2": {
        "occ_motion_fusion": False,
        "occ_trajectory_prior": False,
        "occ_mask_prior": False,
        "occ_flow_prior": False,
    },
    "T9-3": {
        "occ_motion_fusion": False,
        "occ_agent_conditioned": False,
        "occ_trajectory_prior": False,
        "occ_mask_prior": False,
        "occ_flow_prior": False,
    },
    "T9-4": {"gt_score_scaling": False},
    "T9-5": {"gt_reasoning": False},
    "T9-6": {"gt_reasoning": False, "gt_mode2occ": False},
    "T9-7": {"planner_motion": False},
    "T9-8": {"planner_occ": False},
    "T9-9": {"planner_motion": False, "planner_occ": False},
    "T10-global": {"occ_global_integration": False},
    "T10-local": {"occ_local_integration": False},
    "T10-mask": {"occ_attention_mask": False},
    "HPP-ego": {"planner_ego_status": True},
    # Our additions' own ablation (not a paper row): the three occupancy priors off, the paper's
    # switches on (the study's "occupancy priors" row; T9-2 / T9-3 above turn them off too).
    "no-priors": {"occ_trajectory_prior": False, "occ_mask_prior": False, "occ_flow_prior": False},
    # Table 6 / 7 Vanilla IL's network: the plain imitation planner, no L_col.
    "vanilla-il": {"planner_imitation": True, "collision_loss": False},
    "T11-0": {"collision_loss": True, "guide_occupancy": True, "guide_motion": "full"},
    "T11-1": {"collision_loss": False, "guide_occupancy": False, "guide_motion": "none"},
    "T11-2": {"collision_loss": True, "guide_occupancy": False, "guide_motion": "none"},
    "T11-3": {"collision_loss": True, "guide_occupancy": False, "guide_motion": "most_likely"},
    "T11-4": {"collision_loss": True, "guide_occupancy": False, "guide_motion": "full"},
    "T11-5": {"collision_loss": True, "guide_occupancy": True, "guide_motion": "none"},
    "T11-6": {"collision_loss": True, "guide_occupancy": True, "guide_motion": "most_likely"},
}

#: Switches that change the network (Tables 9 and 10); Table 11's are read by losses/refine.
NETWORK_SWITCHES = (
    "occ_score_scaling",
    "occ_motion_fusion",
    "occ_agent_conditioned",
    "gt_score_scaling",
    "gt_reasoning",
    "gt_mode2occ",
    "planner_motion",
    "planner_occ",
    "planner_imitation",
    "occ_global_integration",
    "occ_local_integration",
    "occ_attention_mask",
    "planner_ego_status",
    "occ_trajectory_prior",
    "occ_mask_prior",
    "h_occ_source",
    "occ_full_resolution",
)

#: Network version of a checkpoint / run config -> the defaults that version was built with
#: (read by :func:`hpp.train.network_overrides`; runs saved before the version was recorded
#: are version 1). Version 2: no ego status in plain HPP, H_occ from the predicted joint
#: occupancy.
NETWORK_VERSION = 2
NETWORK_VERSION_DEFAULTS: dict[int, dict[str, Any]] = {
    1: {
        "planner_ego_status": True,
        "ego_status_features": ("vx", "vy", "speed", "acceleration", "yaw_rate"),
        "h_occ_source": "decode",
    },
    2: {},
}


def network_overrides(version: int | None, overrides: dict[str, Any]) -> dict[str, Any]:
    """``overrides`` on top of the defaults of network ``version`` (``None``: a run or checkpoint
    saved before versions were recorded, i.e. version 1)."""
    version = 1 if version is None else int(version)
    if version not in NETWORK_VERSION_DEFAULTS:
        raise ValueError(f"unknown network version {version}; this code knows {sorted(NETWORK_VERSION_DEFAULTS)}")
    return {**NETWORK_VERSION_DEFAULTS[version], **overrides}


#: The CPU-sized network of the small presets (tiny, womd_small, womd_occflow_small): D 64,
#: 4 heads, FFN 128, one encoder layer and Swin block, occupancy widths 64/32/16, window 4,
#: 2 Mode2Occ points; everything else is Table 12's.
NARROW_NETWORK: dict[str, Any] = {
    "d_model": 64,
    "num_heads": 4,
    "ffn_dim": 128,
    "encoder_layers": 1,
    "bev_blocks": 1,
    "occ_dims": (64, 32, 16),
    "window": 4,
    "mode2occ_points": 2,
}

#: Per-preset overrides of the Table 12 defaults.
MODEL_PRESETS: dict[str, dict[str, Any]] = {
    "womd_planning": {},
    "womd_occflow": {},
    "nuscenes": {},
    "carla": {},
    # Table 12 geometry, narrow network (see docs/model_card_womd_small.md for every difference).
    "womd_small": dict(NARROW_NETWORK),
    # Waymo occupancy-flow benchmark (Table 5) on its own grid and horizon (data preset
    # womd_occflow_small = womd_occflow), trainable on a 2-core CPU. Differences from Table 12
    # (WOMD column: D 256, h 8, L 3, K 3, L_p 3, M 6, dropout 0.1, N_A 33, 256x256, 8 s at 1 Hz):
    # D 64 (not 256), h 4 (not 8), FFN 128 (not 4 D = 1024), 1 scene-encoder layer and 1 Swin
    # block (our encoders' budget, not in the paper), occupancy scale widths 64/32/32, Swin /
    # SW-MCA window 4, 2 Mode2Occ points, and the decode grid at 1/8 (bev_stride 8: 32x32
    # cells of 2.5 m; the other presets decode at 1/4) with O^A kept at the decode grid
    # (occ_full_resolution off: no (B, 8, 256, 256, 33) tensor); the occupancy-flow heads
    # (observed / occluded occupancy and backward flow) are on. L, K, L_p, M, dropout, the
    # grid, N_A and the horizon are Table 12's.
    "womd_occflow_small": {
        **NARROW_NETWORK,
        "occ_dims": (64, 32, 32),
        "bev_stride": 8,
        "occ_full_resolution": False,
        "occ_flow_head": True,
        "occ_occluded_head": True,
    },
    "tiny": {
        **NARROW_NETWORK,
        "pe_range_m": 100.0,
    },
}


def get_model_config(
    name: str, data_cfg: DataConfig | None = None, ablation: str | None = None, **overrides: Any
) -> ModelConfig:
    """The model config of preset ``name`` sized by ``data_cfg`` (default: the data preset of
    the same name), with an optional ablation row of :data:`ABLATIONS` and field overrides."""
    if name not in MODEL_PRESETS:
        raise KeyError(f"unknown model preset {name!r}; choose one of {sorted(MODEL_PRESETS)}")
    data_cfg = get_data_config(name) if data_cfg is None else data_cfg
    values: dict[str, Any] = dict(
        name=name,
        num_agents=data_cfg.num_agents,
        num_map_polylines=data_cfg.num_map_polylines,
        points_per_polyline=data_cfg.points_per_polyline,
        history_steps=data_cfg.history_steps,
        future_steps=data_cfg.future_steps,
        plan_steps=data_cfg.plan_steps,
        occupancy_frames=tuple(data_cfg.occupancy_frames),
        grid_height=data_cfg.grid_height,
        grid_width=data_cfg.grid_width,
        pixels_per_meter=data_cfg.pixels_per_meter,
        ego_row=data_cfg.ego_row,
        ego_col=data_cfg.ego_col,
        route_points=data_cfg.route_points,
        dt=data_cfg.dt,
        in_channels=bev_in_channels(data_cfg),
        flow_interval=data_cfg.flow_interval,
        occ_include_ego=data_cfg.occupancy_include_ego,
        occ_agent_types=tuple(int(t) for t in data_cfg.occupancy_types),
    )
    values.update(MODEL_PRESETS[name])
    if ablation is not None:
        if ablation not in ABLATIONS:
            raise KeyError(f"unknown ablation {ablation!r}; choose one of {sorted(ABLATIONS)}")
        values.update(ABLATIONS[ablation])
    known = {f.name for f in fields(ModelConfig)}
    bad = set(overrides) - known
    if bad:
        raise TypeError(f"unknown ModelConfig fields {sorted(bad)}")
    values.update(overrides)
    return ModelConfig(**values)
