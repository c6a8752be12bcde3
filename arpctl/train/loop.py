"""The one training loop, used by both stages: seeded, checkpointed every epoch, resumable exactly.

The batch order of each epoch comes from a generator seeded by (seed, stage, epoch); every other
random draw (augmentation, dropout, IRH noise) comes from torch's global RNG, whose state is saved
with each epoch's checkpoint, so `--resume` ends with the same weights as an uninterrupted run.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from arpctl.train.checkpoint import load_live_weights, load_stage, restore_rng, save_stage, stage_state
from arpctl.train.ema import WeightAverage
from arpctl.train.optimizer import adamw
from arpctl.train.devices import to_device
from arpctl.train.distributed import (average_gradients, barrier, broadcast_buffers, broadcast_parameters,
                                      gather_rng_states, mean_over_ranks)
from arpctl.train.runtime import Runtime, cpu_runtime
from arpctl.util.distributed import sharded_batch
from arpctl.util.errors import UsageError
from arpctl.config import RunConfig
from arpctl.util.fsutil import atomic_write_bytes
from arpctl.data.meta import DatasetMeta
from arpctl.models import build_policy
from arpctl.models.policy import SkillModel, to_tensors
from arpctl.util.progress import Progress
from arpctl.train.schedules import cosine_lr, refine_weight

log = logging.getLogger("arpctl")

METRICS = "metrics.jsonl"


@dataclass
class Split:
    train: np.ndarray          # sample ids
    val: np.ndarray
    train_episodes: list[int]
    val_episodes: list[int]


def split_episodes(ds, val_per_task: int) -> Split:
    """Hold out the last `val_per_task` episodes of every task that has more than that many."""
    episode_of_sample = np.asarray(ds.episode_index_of_sample)
    episodes = sorted(set(episode_of_sample.tolist()))
    first_sample = {e: int(np.argmax(episode_of_sample == e)) for e in episodes}
    task_of = dict(zip(episodes, ds.batch(np.array([first_sample[e] for e in episodes]))["task_index"].tolist()))
    val: list[int] = []
    for task in sorted(set(task_of.values())):
        mine = [e for e in episodes if task_of[e] == task]
        if len(mine) > val_per_task:
            val += mine[len(mine) - val_per_task:] if val_per_task else []
    train = [e for e in episodes if e not in val]
    return Split(ds.sample_ids(train), ds.sample_ids(val) if val else np.zeros(0, dtype=np.int64), train, val)


def append_metrics(run_dir: Path, record: dict) -> None:
    with open(run_dir / METRICS, "a") as f:
        f.write(json.dumps(record) + "\n")


def truncate_metrics(run_dir: Path, stage: str, from_epoch: int) -> None:
    """On resume from `from_epoch` finished epochs, drop the records of epochs trained again (and later stages)."""
    path = run_dir / METRICS
    if not path.exists():
        return
    keep = []
    order = {"tokenizer": 0, "policy": 1}
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        rec_stage = rec.get("stage", "")
        if order.get(rec_stage, 0) < order[stage] or (rec_stage == stage and rec.get("epoch", 0) <= from_epoch):
            keep.append(line)
    atomic_write_bytes(path, ("\n".join(keep) + "\n" if keep else "").encode())


def _mean_logs(logs: list[dict], weights: list[int] | None = None) -> dict:
    keys = {k for entry in logs for k in entry}
    weights = weights or [1] * len(logs)
    return {k: float(np.average([entry[k] for entry in logs if k in entry],
                                weights=[w for entry, w in zip(logs, weights) if k in entry]))
            for k in sorted(keys)}


def evaluate_in_batches(fn: Callable[[dict], dict], ds, sample_ids: np.ndarray, batch_size: int,
                        device: torch.device | None = None) -> dict:
    """The mean of `fn`'s metrics over samples: each batch weighs by its size (an unweighted mean of
    batch means let a last batch of 12 samples count as much as one of 256)."""
    device = device or torch.device("cpu")
    starts = range(0, len(sample_ids), batch_size)
    logs = [fn(to_device(to_tensors(ds.batch(sample_ids[i:i + batch_size])), device)) for i in starts]
    sizes = [len(sample_ids[i:i + batch_size]) for i in starts]
    return _mean_logs(logs, sizes) if logs else {}


class StageTrainer:
    """Runs one stage's epochs: batches, cosine LR, clipping, mixed precision, metrics, checkpoints.

    With several ranks (torchrun), each step's global batch of `batch_size` samples is cut into
    one contiguous slice per rank; gradients are averaged, and rank 0 alone writes.
    """

    def __init__(self, run_dir: Path, stage: str, model: torch.nn.Module, cfg: RunConfig, ds, split: Split,
                 epochs: int, lr: float, weight_decay: float, progress: bool = True,
                 runtime: Runtime | None = None, ema_decay: float = 0.0):
        self.runtime = runtime or cpu_runtime()
        self.ranks, self.device = self.runtime.ranks, self.runtime.device
        self.run_dir, self.stage, self.model, self.cfg = run_dir, stage, model.to(self.device), cfg
        self.ds, self.split, self.epochs, self.lr = ds, split, epochs, lr
        self.progress = progress and self.ranks.main
        self.params = [p for p in model.parameters() if p.requires_grad]
        self.optimizer = adamw(self.params, lr, weight_decay, self.device)
        # validation, evaluation and every checkpoint's model.safetensors use the averaged weights
        self.average = WeightAverage(self.model, ema_decay) if ema_decay > 0 else None
        self.scaler = self.runtime.precision.grad_scaler()
        self.folder = run_dir / stage
        n = len(split.train)
        if n == 0:
            raise ValueError("no training samples")
        world = self.ranks.world
        self.batch_size = min(cfg.train.batch_size, n)
        if self.batch_size % world:
            raise UsageError(f"--batch-size {self.batch_size}: the global batch must divide evenly over "
                             f"{world} processes")
        self.steps_per_epoch = cfg.train.steps_per_epoch or max(1, n // self.batch_size)
        self.total_steps = self.steps_per_epoch * epochs
        if self.ranks.rank > 0:
            # the model is built (same seed, same weights everywhere); augmentation and dropout now
            # draw differently on every rank, rank 0 as a single process would
            torch.manual_seed(cfg.train.seed * 1_000_003 + self.ranks.rank)

    def _order(self, epoch: int) -> np.ndarray:
        """The epoch's sample order, from its own generator: every rank draws the same one, whatever
        else each rank has drawn (augmentation, VQ restarts), and a resumed run draws it again."""
        n = len(self.split.train)
        needed = self.steps_per_epoch * self.batch_size
        stream = (self.cfg.train.seed * 2 + (self.stage == "policy")) * 1_000_003 + epoch
        generator = torch.Generator().manual_seed(stream)
        return torch.cat([torch.randperm(n, generator=generator) for _ in range(math.ceil(needed / n))])[:needed].numpy()

    def _batches(self, epoch: int):
        """This rank's sample ids for each step: its contiguous slice of the global batch."""
        order = self._order(epoch)
        per_rank = self.batch_size // self.ranks.world
        for i in range(self.steps_per_epoch):
            start = i * self.batch_size + self.ranks.rank * per_rank
            yield self.split.train[order[start:start + per_rank]]

    def _resume(self) -> tuple[int, int, dict | None]:
        state = stage_state(self.folder)
        if state is None:
            return 0, 0, None
        state = load_stage(self.folder, self.model, self.optimizer)
        saved_world = state.get("world_size", 1)
        if saved_world != self.ranks.world and not state.get("done"):
            raise UsageError(f"{self.folder}: trained with {saved_world} process(es); resume it with "
                             f"--nproc {saved_world} (got {self.ranks.world})")
        restore_rng(self.folder, self.ranks.rank, self.device)
        if self.average is not None:
            self.average.restore(load_live_weights(self.folder))
        if self.scaler is not None and "grad_scaler" in state:
            self.scaler.load_state_dict(state["grad_scaler"])
        return state["epoch"], state["step"], state

    def _rng_states(self) -> dict[str, torch.Tensor]:
        """Every rank's RNG state; rank 0 saves them all (one process: the usual single "torch" key)."""
        if not self.ranks.active:
            states = {"torch": torch.get_rng_state()}
        else:
            states = {f"torch.rank{r}": s for r, s in enumerate(gather_rng_states(self.device))}
        if self.device.type == "cuda":
            cuda = torch.cuda.get_rng_state(self.device)
            states.update({f"cuda.rank{r}": s for r, s in enumerate(
                gather_rng_states(self.device, cuda) if self.ranks.active else [cuda])})
        return states

    def _step(self, batch: dict, epoch: int, step_loss) -> tuple[torch.Tensor, dict]:
        with sharded_batch(self.ranks.active), self.runtime.precision.autocast():
            loss, entry = step_loss(batch, epoch)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"{self.stage}: loss became {loss.item()}")
        self.optimizer.zero_grad(set_to_none=True)
        (self.scaler.scale(loss) if self.scaler is not None else loss).backward()
        if self.ranks.active:
            average_gradients(self.params, self.ranks.world)
        if self.scaler is not None:
            self.scaler.unscale_(self.optimizer)
        if self.cfg.train.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.params, self.cfg.train.grad_clip)
        if self.scaler is not None:
            self.scaler.step(self.optimizer)
            self.scaler.update()
        else:
            self.optimizer.step()
        if self.ranks.active:
            broadcast_buffers(self.model)
        return loss, entry

    def _averaged(self):
        return self.average.applied() if self.average is not None else contextlib.nullcontext()

    def run(self, step_loss: Callable[[dict, int], tuple[torch.Tensor, dict]],
            validate: Callable[[int], dict], after_epoch: Callable[[int], dict] | None = None) -> dict:
        start_epoch, step, state = self._resume()
        if state is not None:
            if state.get("done"):
                if self.average is not None:
                    self.average.apply_for_good()
                return state
            log.info("%s: resuming %s at epoch %d/%d", self.run_dir, self.stage, start_epoch, self.epochs)
        elif self.ranks.active:
            broadcast_parameters(self.model)
        if self.ranks.main:
            # a kill between an epoch's metrics line and its checkpoint left a record of an epoch trained again
            truncate_metrics(self.run_dir, self.stage, start_epoch)
        log.info("%s: training on %s", self.stage, self.runtime.describe())
        min_lr = self.lr * self.cfg.train.min_lr_ratio
        bar = Progress(self.total_steps, f"{self.stage}", unit="step", enabled=self.progress)
        bar.n = step
        record: dict = {}
        with bar:
            for epoch in range(start_epoch, self.epochs):
                t0 = time.monotonic()
                self.model.train()
                logs = []
                for ids in self._batches(epoch):
                    for group in self.optimizer.param_groups:
                        group["lr"] = cosine_lr(step, self.total_steps, self.lr, min_lr)
                    batch = to_device(to_tensors(self.ds.batch(ids)), self.device)
                    try:
                        loss, entry = self._step(batch, epoch, step_loss)
                    except FloatingPointError as err:
                        raise FloatingPointError(f"{err} at step {step}") from None
                    if self.average is not None:
                        self.average.update(step)
                    step += 1
                    entry["loss"] = loss.item()
                    logs.append(entry)
                    bar.update(1, epoch=epoch + 1, loss=entry["loss"])
                self.model.eval()
                train_logs = _mean_logs(logs)
                if self.ranks.active:
                    train_logs = mean_over_ranks(train_logs, self.device)
                rng = self._rng_states()
                record = {}
                if self.ranks.main:
                    with self._averaged():  # the averaged weights are validated, evaluated and saved
                        record = {"stage": self.stage, "epoch": epoch + 1, "step": step,
                                  "time_s": round(time.monotonic() - t0, 3),
                                  "lr": self.optimizer.param_groups[0]["lr"],
                                  **{f"train/{k}": v for k, v in train_logs.items()},
                                  **{f"val/{k}": v for k, v in validate(epoch).items()}}
                        if after_epoch is not None:
                            record.update(after_epoch(epoch))
                        append_metrics(self.run_dir, record)
                        bar.set(**{k.replace("/", "_"): v for k, v in record.items() if k in self._shown})
                        extra = {"grad_scaler": self.scaler.state_dict()} if self.scaler is not None else {}
                        save_stage(self.folder, self.model, self.optimizer,
                                   {"epoch": epoch + 1, "step": step, "done": epoch + 1 == self.epochs,
                                    "world_size": self.ranks.world, "metrics": record, **extra}, rng=rng,
                                   live=self.average.live_weights() if self.average is not None else None)
                barrier(self.ranks)  # nobody reads the checkpoint (or starts Stage II) before rank 0 wrote it
        if self.average is not None:
            self.average.apply_for_good()
        return {"epoch": self.epochs, "step": step, "done": True, "metrics": record}

    _shown = ("val/recon_l1", "train/recon_l1", "train/retrieval_top1", "train/token_acc", "val/token_acc",
              "success_rate")


def train_tokenizer(run_dir: Path, cfg: RunConfig, ds, meta: DatasetMeta, split: Split,
                    progress: bool = True, runtime: Runtime | None = None) -> SkillModel:
    torch.manual_seed(cfg.train.seed)
    model = SkillModel(cfg, meta)
    trainer = StageTrainer(run_dir, "tokenizer", model, cfg, ds, split, cfg.train.tokenizer_epochs,
                           cfg.train.lr, cfg.train.weight_decay, progress, runtime)

    def validate(epoch: int) -> dict:
        # without held-out episodes, report on a fixed spread of 256 training samples (cheap, comparable)
        ids = split.val if len(split.val) else split.train[np.linspace(0, len(split.train) - 1,
                                                                       min(256, len(split.train))).astype(int)]
        logs = evaluate_in_batches(model.evaluate, ds, ids, 256, trainer.device)
        warn_if_collapsed(epoch, logs, cfg.train.lr, cfg.train.tokenizer_epochs)
        return logs

    trainer.run(lambda batch, epoch: model.loss(batch), validate)
    return model


COLLAPSE_PERPLEXITY = 1.5   # fewer than ~1.5 codes in use: the tokens say nothing about the chunk


def warn_if_collapsed(epoch: int, logs: dict, lr: float, epochs: int) -> None:
    """Say so once when the codebook has collapsed (a saturated FSQ tanh, dead VQ codes): ARP then
    degenerates into its refinement head alone, which no success rate would reveal.

    Checked after the 5th epoch (the collapse seen here was complete by then), or after the last
    epoch of a shorter Stage I."""
    if epoch == min(4, epochs - 1) and logs.get("quant_perplexity", COLLAPSE_PERPLEXITY) < COLLAPSE_PERPLEXITY:
        log.warning("tokenizer: the codebook collapsed (perplexity %.2f after %d epochs): every chunk gets the "
                    "same tokens; try a lower --lr than %g", logs["quant_perplexity"], epoch + 1, lr)


def train_policy(run_dir: Path, cfg: RunConfig, ds, meta: DatasetMeta, split: Split, skill: SkillModel | None,
                 evaluator=None, progress: bool = True, runtime: Runtime | None = None) -> torch.nn.Module:
    """`skill` is the Stage I model on the CPU (None for BC); the policy is built there and moved to the
    runtime's device."""
    # a seed of its own, so Stage II is the same whether Stage I ran in this process or not
    torch.manual_seed(cfg.train.seed + 1)
    policy = build_policy(cfg, meta, skill)
    trainer = StageTrainer(run_dir, "policy", policy, cfg, ds, split, cfg.train.policy_epochs,
                           cfg.train.policy_lr, cfg.train.policy_weight_decay, progress, runtime,
                           ema_decay=cfg.train.policy_ema)
    head = cfg.head

    def step_loss(batch: dict, epoch: int):
        loss, logs = policy.loss(batch, refine_weight(epoch, head.lambda_k, head.lambda_t0))
        logs["lambda"] = refine_weight(epoch, head.lambda_k, head.lambda_t0)
        return loss, logs

    def validate(epoch: int) -> dict:
        if not len(split.val):
            return {}
        return evaluate_in_batches(policy.evaluate, ds, split.val, 256, trainer.device)

    def after_epoch(epoch: int) -> dict:
        if evaluator is None or not evaluator.due(epoch + 1, cfg.train.policy_epochs):
            return {}
        return evaluator.evaluate(policy, epoch + 1)

    trainer.run(step_loss, validate, after_epoch)
    return policy
