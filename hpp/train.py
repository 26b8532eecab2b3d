"""Training: a LightningModule owning model, losses, optimiser and validation metrics, a
DataModule over the scenario store (default), raw files or prepared shards, and the `hpp train`
entry point.

Data (``TrainConfig.data_source``): ``store`` (default) reads the scenario store
(:mod:`hpp.data.store`; raw scenario files given to ``--data`` are written into a cached store
first, once) and builds the samples on the fly in the loader workers
(:mod:`hpp.data.store_dataset`), the BEV rasters and occupancy / flow targets being drawn on the
training device after the batch is moved there; ``raw`` builds every sample, grids included,
from the raw files with numpy (the path before the store); a directory of prepared per-sample
shards (``hpp prepare --format shards``) is read as it is.

Scaling: one CPU to multi-node DDP through Lightning (``--devices N --num-nodes M --strategy
ddp``; torchrun and SLURM launchers work unchanged because Lightning reads their environment).
The data loaders are :class:`~hpp.data.resumable.ResumableDataLoader` objects partitioned per
rank, so a run killed mid-epoch resumes (``--resume``) on the next unseen batch with the same
optimiser, scheduler and sampler state.

Stopping and resuming (:class:`LastCheckpoint` owns ``checkpoints/last.ckpt``). Every way a run
stops leaves a ``last.ckpt`` that resumes exactly: the resumed run's weights equal an
uninterrupted run's bit for bit (CPU, deterministic mode), its data continuing with the next
unseen batch of the same epoch, with or without loader workers, on the store and the raw path.

* ``kill -9`` (or a crash, a lost node): the last checkpoint on disk, written every
  ``checkpoint_every_n_steps`` steps and after every validation; at most that many steps are
  trained again.
* SIGTERM (a scheduler's pre-emption, ``kill``): the step running ends, its checkpoint is
  written, the run stops (exit 0); a second SIGTERM stops at once. Loader workers ignore it (a
  SIGTERM to the whole process group reaches them too); the trainer shuts them down.
* ``max_steps``: the run's length (the cosine schedule spans it, as Lightning's ``max_steps``
  does); the checkpoint of that step is the last one. A later ``--resume`` with a larger
  ``max_steps`` goes on in the same epoch; the schedule is then that of the new length.
* ``max_time``: this invocation stops at the first step that ends after ``max_time`` seconds
  since :func:`train` was called (a job's time slot; each ``--resume`` counts afresh), with
  its checkpoint; the schedule does not depend on it.
* A crash while a checkpoint is written: checkpoints are written to a temporary file, synced and
  renamed over the old one, so the previous ``last.ckpt`` stays whole.

A stop requested at the batch that ends an epoch takes effect after that epoch's validation
(a checkpoint written between the two would resume without the validation).

Recording what each rank trains on (a debugging aid, off by default): with the environment
variable ``HPP_RECORD_SEEN=1`` (:data:`RECORD_SEEN_ENV`) every rank appends one JSON line per
trained batch to ``RUN_DIR/seen_rank{R}.jsonl`` (:class:`SeenBatchRecorder`): the epoch, the
batch's index in it, the global step it was and its samples' ``[scenario_id, current_index,
ego_track_row]``. Set it in the launcher's environment (every rank inherits it). It reads the
batch and changes nothing else (``tests/train/test_ddp.py`` shows DDP ranks training on
disjoint scenarios, and a resumed run going on with the next unseen batch, from these files).

Two-stage schedule (paper Sec. III-F): with privileged perception there are no perception
decoders to warm up, so stage 1 (``warmup_epochs``) trains the scene encoder, MS-OccFormer and
GTFormer level 0 on L_occ + L^0_IL only; stage 2 trains end to end on every term.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import sys
import threading
import time
import warnings
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence

import torch

from hpp.data.batch import HPPBatch, collate
from hpp.data.resumable import ResumableDataLoader, ResumableSampler
from hpp.inference import with_later_switches
from hpp.losses.hpp_loss import HPPLoss, LossConfig
from hpp.model.config import NETWORK_VERSION, network_overrides

try:  # Lightning is the `train` extra; the rest of hpp works without it.
    import lightning.pytorch as pl
except ImportError:  # pragma: no cover
    pl = None


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (paper "Implementation Details": AdamW, lr 1e-4, cosine, 20 epochs).

    Attributes:
        preset: preset name (data + model + refine configs).
        epochs: training epochs.
        batch_size: samples per device and step.
        lr: AdamW learning rate.
        weight_decay: AdamW weight decay.
        grad_clip: gradient-norm clip.
        warmup_epochs: epochs of the paper's stage 1 (0 = end to end from the start).
        min_lr_ratio: cosine annealing floor as a fraction of ``lr``.
        seed: seed of weights, sampler order and dropout.
        num_workers: data-loader workers per device.
        checkpoint_every_n_steps: how often the ``last.ckpt`` is refreshed mid-epoch.
        train_batches_per_epoch: cap on training batches per epoch (a fresh random subset each
            epoch, since the order is reshuffled); ``None`` = the whole training split.
        anchor_samples: training samples whose endpoints fit the intention anchors (k-means)
            at the start of a fresh run.
        every_agent_ego: "every agent an ego" augmentation for the training split.
        data_source: ``store`` (samples built on the fly from the scenario store, grids drawn
            on the device) or ``raw`` (per-sample numpy from the raw files), see the module
            docstring; runs saved before the field existed are ``raw``.
        train_sample_stride: stride (subsampled steps) between the current steps of the
            training samples, replacing the preset's ``sample_stride`` for the training split
            only (1 = every valid current time; the val split keeps the preset's).
        mirror: left/right mirror augmentation of the training split
            (:func:`hpp.data.augment.mirror_scenario`; doubles the training set).
        early_stop_patience: stop when the validation loss has not improved for this many
            validations (``None``: train every epoch); ``best.ckpt`` is the lowest one either way.
        ablation: paper ablation row of the network (see :mod:`hpp.model.config`), or None.
        model_overrides: ModelConfig fields to replace (e.g. ``{"dropout": 0.0}``).
        loss: loss weights (``collision_weight`` is 0 where the network's Table 11 switch
            ``collision_loss`` is off).
        network_version: the network defaults the run was built with
            (:data:`hpp.model.config.NETWORK_VERSION_DEFAULTS`; configs saved before the field
            existed are version 1).
    """

    preset: str = "tiny"
    epochs: int = 20
    batch_size: int = 8
    lr: float = 1e-4
    weight_decay: float = 0.01
    grad_clip: float = 5.0
    warmup_epochs: int = 0
    min_lr_ratio: float = 0.01
    seed: int = 0
    num_workers: int = 0
    checkpoint_every_n_steps: int = 50
    train_batches_per_epoch: int | None = None
    anchor_samples: int = 1000
    every_agent_ego: bool = True
    data_source: str = "store"
    train_sample_stride: int | None = None
    mirror: bool = False
    early_stop_patience: int | None = None
    ablation: str | None = None
    model_overrides: dict[str, Any] = field(default_factory=dict)
    loss: LossConfig = field(default_factory=LossConfig)
    network_version: int = NETWORK_VERSION

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_dict(values: dict[str, Any]) -> "TrainConfig":
        """From :meth:`to_dict`'s form. A saved loss config that predates a field of
        :data:`LATER_LOSS_FIELDS` gets the value that run trained with, not today's default."""
        values = dict(values)
        loss = dict(values.get("loss", {}))
        if loss:
            for name, legacy in LATER_LOSS_FIELDS.items():
                loss.setdefault(name, legacy)
        values["loss"] = LossConfig(**loss)
        values.setdefault("network_version", 1)
        values.setdefault("data_source", "raw")
        return TrainConfig(**values)

    def network_overrides(self) -> dict[str, Any]:
        """The ModelConfig overrides of the run: its network version's defaults, then
        ``model_overrides``."""
        return network_overrides(self.network_version, self.model_overrides)


#: LossConfig fields added after runs had been saved -> the behaviour of the code before them
#: (``mask_supervision``: the blended masks were supervised until the default became "heads").
LATER_LOSS_FIELDS = {"mask_supervision": "blended"}


def _require_lightning() -> None:
    if pl is None:
        raise ImportError("training needs Lightning: pip install 'hpp[train]'")


LightningModuleBase = pl.LightningModule if pl is not None else object


class HPPLightningModule(LightningModuleBase):
    """Model + losses + optimiser + validation metrics."""

    def __init__(self, train_cfg: dict[str, Any] | TrainConfig):
        _require_lightning()
        super().__init__()
        cfg = train_cfg if isinstance(train_cfg, TrainConfig) else TrainConfig.from_dict(train_cfg)
        self.save_hyperparameters({"train_cfg": cfg.to_dict()})
        from hpp.presets import build_model, get_preset

        self.cfg = cfg
        self.preset = get_preset(cfg.preset, cfg.ablation, **cfg.network_overrides())
        self.model = build_model(self.preset)
        loss_cfg = cfg.loss if self.preset.model.collision_loss else replace(cfg.loss, collision_weight=0.0)
        self.criterion = HPPLoss(loss_cfg, occupancy_frames=self.preset.data.occupancy_frames)
        self._val_suite = None

    def forward(self, batch: HPPBatch):
        return self.model(batch)

    def stage(self) -> str:
        return "warmup" if self.current_epoch < self.cfg.warmup_epochs else "end_to_end"

    def training_step(self, batch: HPPBatch, batch_idx: int) -> torch.Tensor:
        terms = self.criterion(self.model(batch), batch, stage=self.stage())
        self.log_dict(
            {f"train/{k}": v.detach() for k, v in terms.items()},
            batch_size=batch.batch_size,
            prog_bar=False,
            on_step=True,
            on_epoch=True,
            sync_dist=False,
        )
        self.log("loss", terms["loss"].detach(), prog_bar=True, batch_size=batch.batch_size, logger=False)
        return terms["loss"]

    def on_validation_epoch_start(self) -> None:
        from hpp.metrics.suite import EvalSuite

        self._val_suite = EvalSuite(self.preset.data)  # metric states live on the CPU

    def validation_step(self, batch: HPPBatch, batch_idx: int) -> None:
        output = self.model(batch)
        terms = self.criterion(output, batch)
        self.log("val/loss", terms["loss"], batch_size=batch.batch_size, on_epoch=True, sync_dist=True, prog_bar=True)
        from hpp.inference import prediction_from_output

        pred = prediction_from_output(output)
        cpu = batch.to("cpu")
        cpu_or_none = lambda x: None if x is None else x.cpu()  # noqa: E731
        self._val_suite.update(
            cpu,
            pred.trajectories.cpu(),
            pred.scores.cpu(),
            pred.plan.cpu(),
            pred.occupancy.cpu(),
            cpu_or_none(pred.occluded_occupancy),
            cpu_or_none(pred.flow),
            plan_heading=cpu_or_none(pred.plan_heading),
        )

    def on_validation_epoch_end(self) -> None:
        results = self._val_suite.compute()
        flat = {
            f"val/{group}/{name}": float(value)
            for group, values in results.items()
            if isinstance(values, dict)
            for name, value in values.items()
        }
        self.log_dict(flat, sync_dist=False)  # torchmetrics states are already reduced across ranks
        if self.trainer.world_size > 1 and self.trainer.log_dir:
            # Every rank writes what it computed, so a run can show that the ranks agree.
            path = Path(self.trainer.default_root_dir) / f"val_metrics_rank{self.global_rank}.json"
            path.write_text(json.dumps({"epoch": self.current_epoch, "step": self.global_step, **flat}))
        if "val/motion/minADE" in flat:
            self.log("val_minADE", flat["val/motion/minADE"], prog_bar=True)

    def configure_optimizers(self):
        optimizer = torch.optim.AdamW(self.parameters(), lr=self.cfg.lr, weight_decay=self.cfg.weight_decay)
        total = max(1, int(self.trainer.estimated_stepping_batches))
        floor = self.cfg.min_lr_ratio

        def cosine(step: int) -> float:
            progress = min(1.0, step / total)
            return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress))

        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, cosine)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        # The random state (dropout masks) goes with the weights, so a resumed run draws the
        # same masks as an uninterrupted one (Lightning saves no RNG state of its own).
        import random

        import numpy as np

        # numpy's key array as a tensor: Lightning reads checkpoints with weights_only=True.
        kind, keys, pos, has_gauss, cached = np.random.get_state()
        checkpoint["rng_states"] = {
            "torch": torch.get_rng_state(),
            "python": random.getstate(),
            "numpy": (kind, torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss), float(cached)),
        }
        if torch.cuda.is_available() and torch.cuda.is_initialized():
            checkpoint["rng_states"]["cuda"] = torch.cuda.get_rng_state_all()

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        import random

        import numpy as np

        states = checkpoint.get("rng_states")
        if states is None:  # saved before the random state was kept
            return
        torch.set_rng_state(states["torch"])
        kind, keys, pos, has_gauss, cached = states["numpy"]
        np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
        random.setstate(states["python"])
        if "cuda" in states and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(states["cuda"])

    def transfer_batch_to_device(self, batch: HPPBatch, device: torch.device, dataloader_idx: int) -> HPPBatch:
        # Batches from the store carry vectors: their grids are drawn here, on the device.
        return batch.to(device).with_rasters(self.preset.data)


class HPPDataModuleResumable(pl.LightningDataModule if pl is not None else object):
    """Train/val loaders over the scenario store, raw scenario files or prepared shards,
    resumable and rank-partitioned (see the module docstring).

    Args:
        preset: preset name.
        paths: a scenario store, scenario files/directories, or one directory of shards from
            `hpp prepare --format shards`.
        batch_size, num_workers, seed, every_agent_ego, train_sample_stride, mirror,
            data_source: see :class:`TrainConfig` (mirror and the stride do not apply to shards).
        max_train_samples, max_val_samples: optional caps (smoke runs, tests).
    """

    def __init__(
        self,
        preset: str,
        paths: Sequence[str],
        batch_size: int,
        num_workers: int = 0,
        seed: int = 0,
        every_agent_ego: bool = True,
        max_train_samples: int | None = None,
        max_val_samples: int | None = None,
        train_sample_stride: int | None = None,
        mirror: bool = False,
        data_source: str = "store",
    ):
        _require_lightning()
        super().__init__()
        if data_source not in DATA_SOURCES:
            raise ValueError(f"data_source must be one of {DATA_SOURCES}, got {data_source!r}")
        self.preset_name = preset
        self.paths = [str(p) for p in paths]
        self.batch_size = batch_size
        self.num_workers = num_workers
        self.seed = seed
        self.every_agent_ego = every_agent_ego
        self.train_sample_stride = train_sample_stride
        self.mirror = mirror
        self.data_source = data_source
        self.max_train_samples = max_train_samples
        self.max_val_samples = max_val_samples
        self.train_set = self.val_set = None
        #: loader state (see ResumableDataLoader.state_dict) to apply to the next training loader:
        #: set by `train(resume=True)` from last.ckpt, because Lightning may start iterating the
        #: loader before it restores its own copy of that state.
        self.resume_loader_state: dict[str, Any] | None = None

    def setup(self, stage: str | None = None) -> None:
        if self.train_set is not None:
            return
        from torch.utils.data import Subset

        from hpp.data.dataset import ScenarioDataset, ShardDataset
        from hpp.presets import get_preset

        data_cfg = get_preset(self.preset_name).data
        train_cfg = (
            data_cfg if self.train_sample_stride is None else data_cfg.with_(sample_stride=self.train_sample_stride)
        )
        if len(self.paths) == 1 and Path(self.paths[0], "index.json").exists():
            if self.mirror or self.train_sample_stride is not None:
                raise ValueError(
                    f"{self.paths[0]} holds prepared shards: mirror and train_sample_stride apply "
                    "to raw scenario files only (train on the scenario files instead)"
                )
            self.train_set = ShardDataset(self.paths[0], split="train")
            self.val_set = ShardDataset(self.paths[0], split="val")
        elif self.data_source == "store":
            from hpp.data.store_dataset import StoreDataset, resolve_store

            store = resolve_store(self.paths)
            self.train_set = StoreDataset(
                store, train_cfg, split="train", every_agent_ego=self.every_agent_ego, mirror=self.mirror
            )
            self.val_set = StoreDataset(store, data_cfg, split="val", every_agent_ego=False)
            if self.max_train_samples is not None:
                self.train_set = self.train_set.head(self.max_train_samples)
            if self.max_val_samples is not None:
                self.val_set = self.val_set.head(self.max_val_samples)
            return
        else:
            self.train_set = ScenarioDataset(
                self.paths, train_cfg, split="train", every_agent_ego=self.every_agent_ego, mirror=self.mirror
            )
            self.val_set = ScenarioDataset(self.paths, data_cfg, split="val", every_agent_ego=False)
        if self.max_train_samples is not None:
            self.train_set = Subset(self.train_set, range(min(self.max_train_samples, len(self.train_set))))
        if self.max_val_samples is not None:
            self.val_set = Subset(self.val_set, range(min(self.max_val_samples, len(self.val_set))))

    def _loader(self, dataset, shuffle: bool):
        trainer = getattr(self, "trainer", None)
        rank = trainer.global_rank if trainer is not None else 0
        world = trainer.world_size if trainer is not None else 1
        from hpp.data.store_dataset import StoreDataset, store_loader

        if isinstance(dataset, StoreDataset):
            return store_loader(
                dataset,
                self.batch_size,
                shuffle=shuffle,
                seed=self.seed,
                rank=rank,
                world_size=world,
                num_workers=self.num_workers,
                deferred_rasters=True,
            )
        sampler = ResumableSampler(len(dataset), shuffle=shuffle, seed=self.seed, rank=rank, world_size=world)
        return ResumableDataLoader(
            dataset,
            sampler,
            batch_size=self.batch_size,
            num_workers=self.num_workers,
            collate_fn=collate,
            persistent_workers=self.num_workers > 0,
        )

    def train_dataloader(self):
        loader = self._loader(self.train_set, shuffle=True)
        if self.resume_loader_state is not None:
            loader.load_state_dict(self.resume_loader_state)
            self.resume_loader_state = None
        return loader

    def val_dataloader(self):
        return self._loader(self.val_set, shuffle=False)


#: Values of :attr:`TrainConfig.data_source`.
DATA_SOURCES = ("store", "raw")


def _atomic_checkpoint_io():
    """A CheckpointIO that writes ``path.tmp-<pid>``, syncs it to disk and renames it over
    ``path`` (then syncs the directory), so a process killed or crashing while it saves
    (``kill -9``, a pre-empted node, a full disk) never leaves a truncated ``last.ckpt``: the
    previous one stays whole. Lightning's own save writes the file in place."""
    from lightning.pytorch.plugins.io import TorchCheckpointIO

    class AtomicTorchCheckpointIO(TorchCheckpointIO):
        def save_checkpoint(self, checkpoint, path, storage_options=None) -> None:
            atomic_torch_save(checkpoint, path)

    return AtomicTorchCheckpointIO()


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> None:
    """``torch.save(obj, path)`` that replaces ``path`` only once the new file is complete and
    on disk; on any error the temporary file is removed and ``path`` is left as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    try:
        torch.save(obj, tmp)  # by path, as Lightning does (the file torch.load(mmap=True) reads)
        with open(tmp, "rb") as handle:
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    try:  # the rename itself survives a power loss only once the directory is synced
        directory = os.open(path.parent, os.O_RDONLY)
    except OSError:  # pragma: no cover - e.g. a platform without directory handles
        return
    try:
        os.fsync(directory)
    except OSError:  # pragma: no cover - some filesystems refuse to sync a directory
        pass
    finally:
        os.close(directory)


def _remove_dead_writers_files(directory: Path) -> None:
    """Remove the temporary files (:func:`atomic_torch_save`) of writers that died mid-write: the
    name holds the writer's pid; a file of a live process (another DDP rank) is left alone."""
    for tmp in directory.glob("*.tmp-*") if directory.is_dir() else ():
        pid = tmp.name.rpartition(".tmp-")[2]
        if not pid.isdigit():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            tmp.unlink(missing_ok=True)
        except PermissionError:  # a live process of another user
            pass


_DURATION = re.compile(r"^\s*(\d+(?:\.\d*)?|\.\d+)\s*([smhd]?)\s*$")


def parse_duration(text: str | float | int) -> float:
    """Seconds of a duration: a number of seconds (``"5400"``, ``"90.5"``), a number with a unit
    (``"90m"``, ``"1.5h"``, ``"2d"``; s, m, h, d) or colon fields ``MM:SS``, ``HH:MM:SS``,
    ``DD:HH:MM:SS`` (Lightning's ``max_time`` form). A negative or malformed value is a
    ``ValueError``."""
    if isinstance(text, (int, float)):
        seconds = float(text)
    elif ":" in text:
        fields = text.strip().split(":")
        if not 2 <= len(fields) <= 4 or not all(re.fullmatch(r"\d+(\.\d*)?", f) for f in fields):
            raise ValueError(f"duration {text!r}: expected SECONDS, MM:SS, HH:MM:SS or DD:HH:MM:SS")
        seconds = 0.0
        for value, unit in zip(reversed(fields), (1, 60, 3600, 86400)):
            seconds += float(value) * unit
    else:
        match = _DURATION.match(text)
        if match is None:
            raise ValueError(f"duration {text!r}: expected SECONDS, a number with s/m/h/d, or HH:MM:SS")
        seconds = float(match.group(1)) * {"": 1, "s": 1, "m": 60, "h": 3600, "d": 86400}[match.group(2)]
    if not math.isfinite(seconds) or seconds < 0:
        raise ValueError(f"duration {text!r}: must be a finite number of seconds >= 0")
    return seconds


class StopRequested(Exception):
    """A stop asked for while the run trains (SIGTERM, ``max_time``): raised by
    :class:`LastCheckpoint` once the state of the last finished step is in ``last.ckpt``;
    :func:`train` catches it and returns.

    Attributes:
        reason: what asked for the stop (``"SIGTERM"``, ``"--max-time"``, ...).
        step: the global step the checkpoint holds.
    """

    def __init__(self, reason: str, step: int):
        super().__init__(f"stopped by {reason} at step {step}")
        self.reason = reason
        self.step = step


if pl is not None:
    from lightning.pytorch.callbacks import ModelCheckpoint as _ModelCheckpoint
    from lightning.pytorch.trainer.states import TrainerFn as _TrainerFn
else:  # pragma: no cover
    _ModelCheckpoint = object


class LastCheckpoint(_ModelCheckpoint):
    """Writes ``last.ckpt`` only at points Lightning resumes exactly, and turns SIGTERM and
    ``max_time`` into a stop at such a point.

    Lightning resumes exactly (loader position, optimiser, scheduler, RNG, loop counters) a
    checkpoint written at the end of a training batch, or at the end of a validation. It does
    not resume exactly one written once a run stopped mid-epoch (``max_steps``,
    ``Trainer.should_stop``): the loops then count the epoch as finished and the resumed run
    skips the rest of it. Nor one written at the batch that ends an epoch before that epoch's
    validation: the resumed run skips the validation (early stopping and ``best.ckpt`` differ).
    ``Trainer.should_stop`` mid-epoch also runs a validation an uninterrupted run would not. So
    this callback saves

    * every ``every_n_train_steps`` steps and at the run's last step (``max_steps`` or the last
      batch of the last epoch), at the end of the batch, or after the validation that follows
      it (the batch that ends an epoch, a ``val_check_interval`` batch);
    * after every validation (it runs after ``best.ckpt``'s callback and early stopping, so
      their new state is in it);
    * when a stop is asked for: SIGTERM (its handler only sets a flag; a second SIGTERM kills
      the process as usual) or ``max_time_s`` elapsed since ``start_time``, at the first batch
      end (or validation end, as above) after it, then raises :class:`StopRequested` at the next
      batch start or epoch end (after Lightning logged the step);

    and never at an epoch's or the training's end, nor on an exception (a crash mid-step leaves
    the previous checkpoint). Under DDP every rank stops at the same step: the ranks agree on a
    stop by an all-reduce at every batch and validation end.

    Args:
        dirpath: the checkpoint directory (``last.ckpt`` is written there).
        every_n_train_steps: steps between periodic saves (0: none).
        max_time_s: seconds after ``start_time`` to stop at (``None``: no limit).
        start_time: ``time.monotonic()`` the time limit counts from (default: now).
    """

    def __init__(
        self,
        dirpath: str | os.PathLike,
        every_n_train_steps: int,
        max_time_s: float | None = None,
        start_time: float | None = None,
    ):
        super().__init__(
            dirpath=dirpath,
            every_n_train_steps=every_n_train_steps,
            save_top_k=0,
            save_last=True,
            enable_version_counter=False,
        )
        self.max_time_s = max_time_s
        self.start_time = time.monotonic() if start_time is None else start_time
        self._sigterm = False
        self._previous_sigterm_handler: Any = None
        #: "save", or the reason of a stop, to act on at the end of the validation that follows.
        self._after_validation: str | None = None
        #: ``(reason, step)`` of a stop whose checkpoint is written: raised at the next hook.
        self._stop: tuple[str, int] | None = None

    @property
    def state_key(self) -> str:
        # The plain ModelCheckpoint's key: a last.ckpt written before this class existed gives
        # it that callback's state.
        return super().state_key.replace(type(self).__qualname__, "ModelCheckpoint", 1)

    # -- SIGTERM ---------------------------------------------------------------------------

    def on_train_start(self, trainer, pl_module) -> None:
        # Installed once Lightning has installed its own (Trainer._run, before training): its
        # handler does not save, and under DDP it broadcasts from inside the signal handler.
        if threading.current_thread() is threading.main_thread():
            self._previous_sigterm_handler = signal.signal(signal.SIGTERM, self._on_sigterm)

    def _on_sigterm(self, signum, frame) -> None:
        if self._sigterm:  # asked twice: die now, as without a handler
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGTERM)
            return
        self._sigterm = True
        print(
            "hpp train: SIGTERM: stopping once this step is saved (a second SIGTERM stops at once)",
            file=sys.stderr,
            flush=True,
        )

    def teardown(self, trainer, pl_module, stage: str) -> None:
        super().teardown(trainer, pl_module, stage)
        if self._previous_sigterm_handler is not None and signal.getsignal(signal.SIGTERM) == self._on_sigterm:
            signal.signal(signal.SIGTERM, self._previous_sigterm_handler)
        self._previous_sigterm_handler = None

    # -- when to save and stop ---------------------------------------------------------------

    @staticmethod
    def _inactive(trainer) -> bool:
        return bool(trainer.fast_dev_run) or trainer.state.fn != _TrainerFn.FITTING or trainer.sanity_checking

    def _stop_request(self, trainer) -> str | None:
        """Why the run should stop now, or None. Collective under DDP (all ranks call it)."""
        reason = None
        if self._sigterm or trainer.received_sigterm:
            reason = "SIGTERM"
        elif self.max_time_s is not None and time.monotonic() - self.start_time >= self.max_time_s:
            reason = "--max-time"
        if trainer.world_size > 1:
            stop_any = trainer.strategy.reduce_boolean_decision(reason is not None, all=False)
            if stop_any and reason is None:
                reason = "a stop on another rank"
        return reason

    @staticmethod
    def _epoch_ends(trainer) -> bool:
        progress = trainer.fit_loop.epoch_loop.batch_progress
        return bool(progress.is_last_batch) or progress.current.ready >= trainer.num_training_batches

    def _run_ends(self, trainer) -> bool:
        """Whether the step just trained is the run's last (Lightning ends the run after it)."""
        if trainer.max_steps != -1 and trainer.global_step >= trainer.max_steps:
            return True
        max_epochs = trainer.max_epochs
        return (
            max_epochs is not None
            and max_epochs != -1
            and trainer.current_epoch + 1 >= max_epochs
            and self._epoch_ends(trainer)
        )

    def _save(self, trainer) -> None:
        self._save_last_checkpoint(trainer, self._monitor_candidates(trainer))

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if self._inactive(trainer):
            return
        stop = self._stop_request(trainer)
        periodic = self._every_n_train_steps >= 1 and trainer.global_step % self._every_n_train_steps == 0
        ends = self._run_ends(trainer)
        if not (periodic or ends or stop):
            return
        epoch_loop = trainer.fit_loop.epoch_loop
        if epoch_loop._should_check_val_fx(trainer.fit_loop._data_fetcher):
            self._after_validation = stop or "save"  # see the class docstring
            return
        self._save(trainer)
        if stop and not ends:
            self._stop = (stop, trainer.global_step)

    def on_validation_end(self, trainer, pl_module) -> None:
        if self._inactive(trainer):
            return
        stop = self._stop_request(trainer)
        pending, self._after_validation = self._after_validation, None
        if stop is None and pending not in (None, "save"):
            stop = pending
        self._save(trainer)
        # A run that ends here (its last step, early stopping) ends as it would have anyway.
        if stop and not self._run_ends(trainer) and not trainer.should_stop:
            self._stop = (stop, trainer.global_step)

    def _raise_if_stopping(self) -> None:
        if self._stop is not None:
            reason, step = self._stop
            self._stop = None
            raise StopRequested(reason, step)

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self._raise_if_stopping()

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        # Lightning runs the epoch-end validation before this hook; a save still pending here
        # waited for a validation that did not run (no validation batches: --max-val-samples 0,
        # or fewer validation scenarios than DDP ranks), so it is written now.
        if not self._inactive(trainer) and self._after_validation is not None:
            pending, self._after_validation = self._after_validation, None
            self._save(trainer)
            if pending != "save" and not self._run_ends(trainer):
                self._stop = (pending, trainer.global_step)
        self._raise_if_stopping()

    def on_train_end(self, trainer, pl_module) -> None:
        pass  # the run's last step was saved where it ended (see on_train_batch_end)


#: Environment variable that turns :class:`SeenBatchRecorder` on (``1``; empty or ``0``: off).
RECORD_SEEN_ENV = "HPP_RECORD_SEEN"


def _record_seen_requested() -> bool:
    return os.environ.get(RECORD_SEEN_ENV, "").strip() not in ("", "0")


class SeenBatchRecorder(pl.Callback if pl is not None else object):
    """Appends, after every training step, what this rank trained on to
    ``RUN_DIR/seen_rank{R}.jsonl`` (on with ``HPP_RECORD_SEEN=1``, see the module docstring).

    One JSON object a line: ``rank``, ``epoch``, ``batch`` (Lightning's batch index in the
    epoch), ``step`` (the global step once this batch's optimiser step is done: the step a
    checkpoint written now holds) and ``samples``, the batch's ``[scenario_id, current_index,
    ego_track_row]`` in batch order (the ego is agent slot 0). Written at the end of the step and
    flushed, so a run stopped by SIGTERM or ``--max-time`` has exactly its trained batches in the
    file; the file is appended to, so after ``--resume`` it goes on where it stopped (after a
    ``kill -9`` the steps trained since the last checkpoint appear twice: they are trained
    again). Validation batches are not recorded.
    """

    def on_train_batch_end(self, trainer, pl_module, outputs, batch: HPPBatch, batch_idx: int) -> None:
        ego_rows = batch.agent_track_index[:, 0].tolist()
        record = {
            "rank": int(trainer.global_rank),
            "epoch": int(trainer.current_epoch),
            "batch": int(batch_idx),
            "step": int(trainer.global_step),
            "samples": [
                [scenario, int(current), int(ego)]
                for scenario, current, ego in zip(batch.scenario_id, batch.current_index.tolist(), ego_rows)
            ],
        }
        path = Path(trainer.default_root_dir) / f"seen_rank{trainer.global_rank}.jsonl"
        with open(path, "a") as handle:
            handle.write(json.dumps(record) + "\n")


def training_endpoints(dataset, max_samples: int, seed: int = 0):
    """Endpoints of the agents' logged futures in each agent's own frame at the current step,
    with their types, from up to ``max_samples`` random training samples: ``((K, 2), (K,))``.
    Used to fit the intention anchors by k-means (paper Sec. III-D)."""
    import numpy as np

    from hpp.errors import DataError

    if len(dataset) == 0:
        raise DataError(
            "no training samples: every scenario of --data was unreadable, of another split or too "
            "short for the preset's history and future (the skipped files are listed above)"
        )
    rng = np.random.default_rng(seed)
    picks = rng.permutation(len(dataset))[:max_samples]
    ends, kinds = [], []
    for item in picks:
        sample = dataset[int(item)]
        valid = sample.agent_future_valid & sample.agent_valid[:, None]
        has = valid.any(-1)
        if not has.any():
            continue
        last = valid.shape[-1] - 1 - np.argmax(valid[:, ::-1], axis=-1)
        end = sample.agent_future[np.arange(len(last)), last, :2]
        current = sample.agent_history[:, -1]
        offset = end - current[:, :2]
        cos, sin = current[:, 2], current[:, 3]
        local = np.stack([cos * offset[:, 0] + sin * offset[:, 1], -sin * offset[:, 0] + cos * offset[:, 1]], -1)
        ends.append(local[has])
        kinds.append(sample.agent_type[has])
    if not ends:
        raise DataError(f"no agent with a logged future in {len(picks)} training samples: no anchors to fit")
    return np.concatenate(ends), np.concatenate(kinds)


def _warn_if_epoch_counted_done(
    saved_epoch: int, fit_loop: dict[str, Any], loader_state: dict[str, Any] | None, path: Path
) -> None:
    """A last.ckpt written by hpp before :class:`LastCheckpoint` when ``--max-steps`` stopped a run
    mid-epoch says (Lightning's fit loop) that the epoch is finished while the loader says it is
    not (Lightning issue #19617 and relatives): the resumed run then trains one partial epoch
    less than an uninterrupted one. Such a file still resumes, as it did; today's code no longer
    writes one (kill -9 and step checkpoints were never affected). Said, not hidden."""
    if not loader_state or not loader_state.get("batches_done"):
        return
    if fit_loop.get("epoch_loop.batch_progress", {}).get("is_last_batch", True):
        return  # the epoch really ended (a finished run, or a checkpoint at the epoch's end)
    if saved_epoch > int(loader_state.get("epoch", 0)):
        warnings.warn(
            f"{path}: written by an older hpp when --max-steps stopped the run after "
            f"{loader_state['batches_done']} batches of epoch {loader_state['epoch']}; Lightning counts "
            f"that epoch as finished, so the resumed run skips its remaining batches (an uninterrupted "
            f"run would not)",
            RuntimeWarning,
            stacklevel=3,
        )


def train(
    cfg: TrainConfig,
    data: Sequence[str],
    out_dir: str | Path,
    *,
    devices: int | str = 1,
    num_nodes: int = 1,
    strategy: str = "auto",
    precision: str = "32-true",
    accelerator: str = "auto",
    resume: bool = False,
    max_steps: int = -1,
    max_time: float | str | None = None,
    max_train_samples: int | None = None,
    max_val_samples: int | None = None,
    limit_val_batches: float | int = 1.0,
    val_check_interval: float | int = 1.0,
    enable_progress_bar: bool = True,
) -> Path:
    """Train and return the path of the best checkpoint (``out_dir/checkpoints/best.ckpt``).

    ``max_steps``: the run's length in optimiser steps (-1: ``cfg.epochs`` epochs); ``max_time``:
    stop this invocation after so long (seconds or :func:`parse_duration`'s forms), counted from
    this call. A stop by either, by SIGTERM or by a kill leaves a ``last.ckpt`` that
    ``resume=True`` continues exactly (module docstring); a stopped run returns normally, saying
    on stderr where it stopped. ``HPP_RECORD_SEEN=1`` in the environment records every rank's
    trained batches (:class:`SeenBatchRecorder`)."""
    _require_lightning()
    from lightning.pytorch.callbacks import EarlyStopping, LearningRateMonitor, ModelCheckpoint
    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
    from lightning.pytorch.utilities.exceptions import SIGTERMException

    start_time = time.monotonic()
    max_time_s = None if max_time is None else parse_duration(max_time)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    config_path = out_dir / "config.json"
    last = out_dir / "checkpoints" / "last.ckpt"
    _remove_dead_writers_files(last.parent)
    if resume:
        if not last.exists():
            raise FileNotFoundError(f"--resume: no checkpoint at {last}")
        saved = TrainConfig.from_dict(json.loads(config_path.read_text())["train"])
        if saved != cfg:
            cfg = saved  # the run's own config wins on resume
        # Only the loop state and the parameter names are read here (Lightning loads the whole
        # file again): mmap leaves the weights and optimiser tensors on disk.
        saved_ckpt = torch.load(last, map_location="cpu", weights_only=False, mmap=True)
        saved_epoch = int(saved_ckpt.get("epoch", 0))
        # Lightning's CSV logger deletes an existing metrics.csv when it starts: keep the part
        # logged before this resume beside it (hpp.viz.training.read_metrics joins the parts).
        metrics_csv = out_dir / "logs" / "metrics.csv"
        if metrics_csv.exists():
            part = metrics_csv.with_name(f"metrics_before_step{int(saved_ckpt.get('global_step', 0))}.csv")
            if part.exists():
                # Resumed from this step before: metrics.csv holds only rows from this step on,
                # which the resumed run logs again (and read_metrics would drop); the older part
                # holds the rows before it and must not be overwritten.
                metrics_csv.unlink()
            else:
                metrics_csv.rename(part)
        saved_fit_loop = saved_ckpt.get("loops", {}).get("fit_loop", {})
        # A run saved before a later network switch resumes with its own network (switch off).
        overrides = with_later_switches(cfg.model_overrides, saved_ckpt.get("state_dict", {}), prefix="model.")
        del saved_ckpt
        if overrides != cfg.model_overrides:
            cfg = replace(cfg, model_overrides=overrides)
    else:
        config_path.write_text(
            json.dumps(
                {
                    "train": cfg.to_dict(),
                    "data": [str(p) for p in data],
                    "devices": devices,
                    "num_nodes": num_nodes,
                    "strategy": strategy,
                    "precision": precision,
                },
                indent=1,
            )
        )
    pl.seed_everything(cfg.seed, workers=True)
    module = HPPLightningModule(cfg)
    datamodule = HPPDataModuleResumable(
        cfg.preset,
        data,
        cfg.batch_size,
        cfg.num_workers,
        cfg.seed,
        cfg.every_agent_ego,
        max_train_samples,
        max_val_samples,
        train_sample_stride=cfg.train_sample_stride,
        mirror=cfg.mirror,
        data_source=cfg.data_source,
    )
    if resume:
        loader_states = saved_fit_loop.get("state_dict", {}).get("combined_loader", [])
        datamodule.resume_loader_state = loader_states[0] if loader_states else None
        _warn_if_epoch_counted_done(saved_epoch, saved_fit_loop, datamodule.resume_loader_state, last)
    if not resume and cfg.anchor_samples > 0:  # on resume the anchors come back with the weights
        datamodule.setup("fit")
        endpoints, types = training_endpoints(datamodule.train_set, cfg.anchor_samples, cfg.seed)
        module.model.set_anchors_from_endpoints(endpoints, types, seed=cfg.seed)
    # last.ckpt is refreshed every N steps (so a kill loses at most N steps), at every validation,
    # at the run's last step and at a stop (LastCheckpoint); best.ckpt follows the validation
    # loss. LastCheckpoint comes last: at a validation's end it saves the others' new state.
    last_ckpt = LastCheckpoint(
        out_dir / "checkpoints", cfg.checkpoint_every_n_steps, max_time_s=max_time_s, start_time=start_time
    )
    best_ckpt = ModelCheckpoint(
        dirpath=out_dir / "checkpoints",
        filename="best",
        monitor="val/loss",
        mode="min",
        save_top_k=1,
        save_last=False,
        enable_version_counter=False,
    )
    trainer = pl.Trainer(
        default_root_dir=out_dir,
        max_epochs=cfg.epochs,
        max_steps=max_steps,
        devices=devices,
        num_nodes=num_nodes,
        strategy=strategy,
        precision=precision,
        accelerator=accelerator,
        gradient_clip_val=cfg.grad_clip,
        deterministic=True,
        use_distributed_sampler=False,
        enable_progress_bar=enable_progress_bar,
        # The CSV log is flushed every step, so a killed run loses at most the step it was in
        # (the resumed part continues from the last checkpoint, hpp.viz.training.read_metrics).
        logger=[
            CSVLogger(out_dir, name="logs", version="", flush_logs_every_n_steps=1),
            TensorBoardLogger(out_dir, name="tb", version=""),
        ],
        callbacks=[LearningRateMonitor("step")]
        + (
            [EarlyStopping("val/loss", patience=cfg.early_stop_patience, mode="min")]
            if cfg.early_stop_patience is not None
            else []
        )
        + ([SeenBatchRecorder()] if _record_seen_requested() else [])
        + [best_ckpt, last_ckpt],
        limit_val_batches=limit_val_batches,
        val_check_interval=val_check_interval,
        log_every_n_steps=1,
        limit_train_batches=cfg.train_batches_per_epoch or 1.0,
        plugins=[_atomic_checkpoint_io()],
    )
    try:
        trainer.fit(module, datamodule=datamodule, ckpt_path=str(last) if resume else None)
    except StopRequested as stop:
        if trainer.is_global_zero:
            print(
                f"hpp train: stopped by {stop.reason} after step {stop.step}; {last} holds it, "
                "--resume continues exactly",
                file=sys.stderr,
                flush=True,
            )
    except SIGTERMException:  # Lightning's own stop: SIGTERM came before the first step
        if trainer.is_global_zero:
            print("hpp train: stopped by SIGTERM before training; nothing new to save", file=sys.stderr, flush=True)
    return out_dir / "checkpoints" / "best.ckpt"
