"""Training the study's runs: one directory per (variant, seed), resumable."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Sequence

from hpp.errors import StudyError
from hpp.study.cache import sha256_file, write_json
from hpp.study.config import Run, StudyConfig


def train_config(study: StudyConfig, run: Run):
    """The :class:`~hpp.train.TrainConfig` of one run."""
    from hpp.losses.hpp_loss import LossConfig
    from hpp.train import TrainConfig

    shared = dict(study.train)
    return TrainConfig(
        preset=study.preset,
        seed=run.seed,
        ablation=run.variant.ablation,
        model_overrides={**study.model_overrides, **run.variant.model_overrides},
        loss=LossConfig(**dict(run.variant.loss)),
        epochs=study.steps,
        early_stop_patience=None,
        **shared,
    )


def _global_step(ckpt: Path) -> int:
    import torch

    # mmap: only the loop counters are read, the tensors stay on disk.
    return int(torch.load(ckpt, map_location="cpu", weights_only=False, mmap=True).get("global_step", 0))


def read_marker(out: Path, run: Run) -> dict | None:
    """``trained.json`` of a finished run (its ``model.pt`` exists too), else ``None``."""
    run_dir = Path(out) / "runs" / run.id
    marker = run_dir / "trained.json"
    if not (marker.exists() and (run_dir / "model.pt").exists()):
        return None
    return json.loads(marker.read_text())


def ensure_trained(study: StudyConfig, run: Run, data: Sequence[str], out: Path, progress: bool = True) -> str:
    """Train ``run`` unless it is done; returns ``"cached"``, ``"resumed"`` or ``"trained"``.
    Writes ``model.pt`` (:func:`hpp.inference.export_checkpoint` of the last step) and
    ``trained.json``."""
    from hpp.inference import export_checkpoint
    from hpp.train import TrainConfig, train

    cfg = train_config(study, run)
    run_dir = out / "runs" / run.id
    marker = run_dir / "trained.json"
    last = run_dir / "checkpoints" / "last.ckpt"
    config_json = run_dir / "config.json"
    if config_json.exists():
        saved = TrainConfig.from_dict(json.loads(config_json.read_text())["train"])
        if saved != cfg:
            raise StudyError(
                f"{run_dir} was trained with another configuration than the study now asks for "
                f"({_config_diff(saved.to_dict(), cfg.to_dict())}); delete it or use another --out"
            )
    if read_marker(out, run) is not None:
        return "cached"
    # Trained to the budget but stopped before the export: nothing to train.
    status = "cached"
    done = last.exists() and _global_step(last) >= study.steps
    if not done:
        resume = last.exists()
        status = "resumed" if resume else "trained"
        print(
            f"hpp study: {'resuming' if resume else 'training'} {run.row} ({run.id}) to {study.steps} steps",
            file=sys.stderr,
        )
        train(
            cfg,
            data,
            run_dir,
            resume=resume,
            max_steps=study.steps,
            max_train_samples=study.max_train_samples,
            max_val_samples=study.max_val_samples,
            limit_val_batches=study.val_batches,
            enable_progress_bar=progress,
        )
    step = _global_step(last) if last.exists() else 0
    if step != study.steps:
        raise StudyError(
            f"{run_dir}: training stopped at step {step}, not {study.steps} (is the train split smaller "
            "than one batch, or did Lightning stop early?)"
        )
    model_pt = export_checkpoint(last, run_dir / "model.pt")
    write_json(
        marker,
        {
            "run": run.id,
            "row": run.row,
            "global_step": step,
            "train": cfg.to_dict(),
            "model_sha256": sha256_file(model_pt),
            "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
        },
    )
    return status


def _config_diff(a: dict, b: dict) -> str:
    keys = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    return ", ".join(f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in keys)
