# Ablation study v2 (issue 31): the paper's ablations at small scale, one change per row, three
# seeds per variant, Holm-corrected claims (`hpp study`; hpp/study/__init__.py has the protocol):
#
#     hpp study benchmarks/study_v2.yaml --plan                                # runs, budget, state
#     OMP_NUM_THREADS=1 hpp study benchmarks/study_v2.yaml --out runs/study_v2 --results docs/results/study_v2
#
# Budget: 9 variants x 3 seeds = 27 runs x 6,000 optimiser steps = 162,000 steps at batch 8, i.e.
# 48,000 samples seen per run (v1, study_default.yaml: 1,200 steps = 9,600 samples; 5x) and
# 144,000 per variant. Measured on the 2-core dev machine (AMD EPYC, womd_small, batch 8, one
# torch thread + one loader worker; the figures of study_default.yaml / issue 15, not re-measured
# for v2: same network, same data path): ~0.8 steps/s alone, 0.53 steps/s beside another
# training job. Training is 162,000 / 0.8 = 56 h alone (85 h shared), plus ~45 s of set-up per
# run (20 min) and ~2 h of evaluation (open loop: 208 val samples of 24 scenarios per run, five
# guidances on each HPP seed; closed loop: the 24 val scenarios at 2 Hz, raw and refined plan of
# every run (Vanilla IL: raw only) plus five guidance rows x 3 seeds = 66 closed loops, ~1 min each): ~58 h end to end
# in one process, ~60 CPU-hours. On 2 cores it is faster as two halves side by side (one torch
# thread each, ~1.3 steps/s together: ~36 h), then one plain invocation writes the tables:
#
#     OMP_NUM_THREADS=1 hpp study benchmarks/study_v2.yaml --out runs/study_v2 --only HPP GameFormer-style "Vanilla IL" T9-3 "Occupancy priors" &
#     OMP_NUM_THREADS=1 hpp study benchmarks/study_v2.yaml --out runs/study_v2 --only T9-6 T9-9 T10-mask "No L_col" &
#     wait; OMP_NUM_THREADS=1 hpp study benchmarks/study_v2.yaml --out runs/study_v2 --results docs/results/study_v2
#
# or `--ray` on a cluster (one task per run, then one per evaluation). Resumable: kill it at any
# point and run the same command again; a finished run (runs/study_v2/runs/<run>/trained.json)
# is never retrained, a partial one resumes from its last checkpoint (at most 100 steps lost),
# finished evaluations are kept. Data: the raw WOMD files below go through the scenario store as
# `hpp train` reads them (written once into $HPP_CACHE/stores/, samples built in the loader
# workers); `--data STORE` gives a store made by `hpp prepare` instead.
#
# Rows: every row changes exactly one thing against the row it names (`changes`, checked by
# hpp.study.changes.check_one_change: require_one_change), except Table 6's two baselines,
# which are other methods and say so (hpp.study.changes.CHANGES, baseline=True).
name: v2
preset: womd_small
steps: 6000
require_one_change: true
budget_note: "27 runs (9 variants x seeds 0, 1, 2) x 6000 steps = 162,000 optimiser steps at batch 8 (48,000 samples seen per run, 5x v1); ~56 h of training at 0.8 steps/s + ~2.3 h of set-up and evaluation on 2 CPU cores (~36 h as two halves side by side)"
seeds: [0, 1, 2]
data:
  - ../shared/data/womd/scenarionet
  - ../shared/data/womd/scenario
train:
  batch_size: 8
  lr: 3.0e-4                  # the shipped womd_small recipe (as v1)
  num_workers: 1              # one loader process beside the one torch thread
  train_sample_stride: 1      # every valid current time of the training scenarios
  anchor_samples: 500
  checkpoint_every_n_steps: 100
  train_batches_per_epoch: 300  # a validation (loss curve only) every 300 steps
val_batches: 10
eval:
  max_eval_samples: null      # every val sample (womd_small: 208 from 24 scenarios)
  batch_size: 8
  closed_loop_scenarios: null # every drivable val scenario
  closed_loop_max_steps: null
  replan_hz: 2.0
  closed_loop_plans: [refined, raw]   # raw: the like-for-like comparison with Vanilla IL (unrefined)
  bootstrap_resamples: 10000  # p-values down to 2e-4: Holm over 25 claims can reject at 0.05
  confidence: 0.95

variants:
  - name: HPP
    paper: "HPP (Tables 6, 7, 9, 10, 11 row 0)"
    guidance: both

  - name: GameFormer-style
    paper: Table 6 GameFormer
    changes: gameformer-style
    note: "MS-OccFormer still runs (no switch removes the module), its output reaches nothing and is not trained"
    model_overrides: {gt_mode2occ: false, planner_occ: false}
    loss: {occupancy_weight: 0, mask_weight: 0}
    guidance: modes
    tables: [table6]

  # The plain imitation planner (ModelConfig.planner_imitation): no GTFormer ego query, no
  # planner layers; only the plan's imitation loss trains (L_IL, L_col, L_occ off), and it is
  # scored and driven on its raw plan (guidance null: no refinement).
  - name: Vanilla IL
    paper: Table 6 / 7 Vanilla IL
    changes: vanilla-il
    model_overrides: {planner_imitation: true}
    loss: {imitation_weight: 0, collision_weight: 0, occupancy_weight: 0, mask_weight: 0}
    guidance: null
    tables: [table6]

  # The paper's row 3 only: motion fusion and agent-conditioned occupancy off, our priors left on
  # (v1's T9-3 also turned them off; they have their own row below).
  - name: T9-3
    paper: "Table 9 ID 3"
    changes: T9-3
    model_overrides: {occ_motion_fusion: false, occ_agent_conditioned: false}
    tables: [table9]
  - name: Occupancy priors
    paper: "ours (not a paper row)"
    changes: occupancy-priors
    ablation: no-priors
    tables: [table9, table10]
  - name: T9-6
    paper: "Table 9 ID 6"
    changes: T9-6
    ablation: T9-6
    tables: [table9]
  - name: T9-9
    paper: "Table 9 ID 9"
    changes: T9-9
    ablation: T9-9
    tables: [table9]
  - name: T10-mask
    paper: "Table 10 w/o attn. mask"
    changes: T10-mask
    ablation: T10-mask
    tables: [table10]
  # Table 11 row 1: no L_col, no guidance; its one change is against row 2 (no guidance, L_col on).
  - name: No L_col
    paper: "Table 11 row 1"
    changes: no-L_col
    against: "T11-2 no guidance"
    loss: {collision_weight: 0}
    guidance: none
    tables: [table11]

# Table 11 at inference on every HPP seed (no retraining); row 0 is HPP itself (guidance both).
guidance_rows:
  - {name: "T11-6 Occ. + most-likely", guidance: occupancy_most_likely, paper: "Table 11 row 6", changes: guidance-occupancy-most-likely}
  - {name: "T11-5 Occ. only", guidance: occupancy, paper: "Table 11 row 5", changes: guidance-occupancy}
  - {name: "T11-4 full motion only", guidance: modes, paper: "Table 11 row 4", changes: guidance-modes}
  - {name: "T11-3 most-likely only", guidance: most_likely, paper: "Table 11 row 3", changes: guidance-most-likely}
  - {name: "T11-2 no guidance", guidance: none, paper: "Table 11 row 2", changes: guidance-none}

# The paper's claims: `row` should be worse than `reference` on `metric` (lower is better for
# collisions and errors, higher for occupancy and success). Verdicts: hpp/study/stats.py
# (pooled over seeds, seed range < effect, Holm-Bonferroni over all 25 claims).
claims:
  # Table 6 (WOMD open loop, network plans).
  - {table: table6, paper: "Table 6: Vanilla IL 4.25 % vs HPP 1.85 %", row: Vanilla IL, reference: HPP, metric: raw.collision,
     statement: "HPP's plans collide less than an imitation-only planner's"}
  - {table: table6, paper: "Table 6: L2 @3 s 1.273 vs 0.881 m", row: Vanilla IL, reference: HPP, metric: raw.l2_3s,
     statement: "HPP's plans are closer to the expert than an imitation-only planner's"}
  - {table: table6, paper: "Table 6: GameFormer 1.98 % vs HPP 1.85 %", row: GameFormer-style, reference: HPP, metric: raw.collision,
     statement: "occupancy (hybrid prediction) lowers collisions against a GameFormer-style planner"}
  - {table: table6, paper: "Table 6: L2 @1 s 0.129 vs 0.092 m", row: GameFormer-style, reference: HPP, metric: raw.l2_1s,
     statement: "HPP's short-term plans are more accurate than a GameFormer-style planner's"}
  - {table: table6, paper: "Table 6: JADE 0.853 vs 0.829 m", row: GameFormer-style, reference: HPP, metric: min_ade,
     statement: "occupancy makes the motion predictions more accurate"}
  # Table 7 (closed loop). Vanilla IL is unrefined, so it is compared with HPP's raw plan (the
  # paper's HPP row without "optim.": 74.28 % success, 10.24 m at 5 s).
  - {table: table7, paper: "Table 7: Vanilla IL 0 % vs HPP 74.28 %", row: Vanilla IL, reference: HPP, metric: cl_raw.success,
     statement: "HPP succeeds more often in closed loop than an imitation-only planner"}
  - {table: table7, paper: "Table 7: position error @5 s 20.52 vs 10.24 m", row: Vanilla IL, reference: HPP, metric: cl_raw.pos_err_5s,
     statement: "HPP drives closer to the expert in closed loop than an imitation-only planner"}
  - {table: table7, paper: "Table 7: position error @5 s GameFormer 12.43 vs HPP 10.24 m", row: GameFormer-style, reference: HPP,
     metric: cl_raw.pos_err_5s, statement: "HPP drives closer to the expert in closed loop than a GameFormer-style planner"}
  # Table 9 (nuScenes in the paper; WOMD here, network plans).
  - {table: table9, paper: "Table 9 ID 3 vs 0: IoU-n. 61.9 vs 63.7", row: T9-3, reference: HPP, metric: occ_iou,
     statement: "motion fusion and agent-conditioned occupancy make the occupancy more accurate"}
  - {table: table9, paper: "Table 9 ID 3 vs 0: minADE 0.748 vs 0.724", row: T9-3, reference: HPP, metric: min_ade,
     statement: "motion fusion and agent-conditioned occupancy make the motion predictions more accurate"}
  - {table: table9, paper: "Table 9 ID 3 vs 0: CR 0.466 vs 0.402", row: T9-3, reference: HPP, metric: raw.collision,
     statement: "motion fusion and agent-conditioned occupancy lower collisions"}
  - {table: table9, paper: "ours: the priors were added for occupancy accuracy (docs/results/design/design_measurements.md)",
     row: Occupancy priors, reference: HPP, metric: occ_iou, statement: "our occupancy priors make the occupancy more accurate"}
  - {table: table9, paper: "Table 9 ID 6 vs 0: minADE 0.747 vs 0.724", row: T9-6, reference: HPP, metric: min_ade,
     statement: "GT-reasoning with Mode2Occ makes the motion predictions more accurate"}
  - {table: table9, paper: "Table 9 ID 6 vs 0: CR 0.436 vs 0.402", row: T9-6, reference: HPP, metric: raw.collision,
     statement: "GT-reasoning with Mode2Occ lowers collisions"}
  - {table: table9, paper: "Table 9 ID 9 vs 0: CR 0.449 vs 0.402", row: T9-9, reference: HPP, metric: raw.collision,
     statement: "hybrid-prediction interactions in the Ego Planner lower collisions"}
  - {table: table9, paper: "Table 9 ID 9 vs 0: ADE 0.997 vs 0.985", row: T9-9, reference: HPP, metric: raw.plan_ade,
     statement: "hybrid-prediction interactions in the Ego Planner lower the planning error"}
  # Table 10.
  - {table: table10, paper: "Table 10: IoU-n. 62.5 vs 63.7", row: T10-mask, reference: HPP, metric: occ_iou,
     statement: "the multi-scale attention masks make the occupancy more accurate"}
  - {table: table10, paper: "Table 10: IoU-n. 62.5 vs 63.7 (AUC here)", row: T10-mask, reference: HPP, metric: occ_auc,
     statement: "the multi-scale attention masks raise the occupancy AUC"}
  # Table 11 (refined plans; collisions over the full planning horizon, 5 s, with the plan's own
  # box heading: planning.collision_rate; the paper's numbers are its "Avg." column).
  - {table: table11, paper: "Table 11 rows 0 vs 4: 0.15 vs 0.20 %", row: "T11-4 full motion only", reference: HPP,
     metric: refined.collision, statement: "occupancy guidance lowers collisions (on top of full-motion guidance)"}
  - {table: table11, paper: "Table 11 rows 0 vs 5: 0.15 vs 0.20 %", row: "T11-5 Occ. only", reference: HPP,
     metric: refined.collision, statement: "motion guidance lowers collisions (on top of occupancy guidance)"}
  - {table: table11, paper: "Table 11 rows 0 vs 6: 0.15 vs 0.20 %", row: "T11-6 Occ. + most-likely", reference: HPP,
     metric: refined.collision, statement: "with occupancy, guiding with every mode collides less than with the most likely one"}
  - {table: table11, paper: "Table 11 rows 4 vs 3: 0.20 vs 0.25 %", row: "T11-3 most-likely only", reference: "T11-4 full motion only",
     metric: refined.collision, statement: "guiding with every mode collides less than with the most likely one"}
  - {table: table11, paper: "Table 11 rows 3 vs 2: 0.25 vs 0.31 %", row: "T11-2 no guidance", reference: "T11-3 most-likely only",
     metric: refined.collision, statement: "most-likely motion guidance lowers collisions"}
  - {table: table11, paper: "Table 11 rows 2 vs 1: 0.31 vs 0.39 %", row: No L_col, reference: "T11-2 no guidance",
     metric: refined.collision, statement: "training with L_col lowers collisions"}
  - {table: table11, paper: "Table 11 rows 5 vs 2: L2 avg. 0.72 vs 0.60 m", row: "T11-5 Occ. only", reference: "T11-2 no guidance",
     metric: refined.plan_ade, statement: "occupancy guidance costs planning accuracy (the paper's trade-off)"}
