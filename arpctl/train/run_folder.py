"""Run folders: their config, their stages' progress, their last metrics, and loading their models."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import torch

from arpctl.config import ConfigError, RunConfig, from_dict
from arpctl.data.meta import DatasetMeta
from arpctl.models import build_policy
from arpctl.models.policy import SkillModel
from arpctl.train.checkpoint import load_stage, stage_state
from arpctl.util.errors import ArpctlError
from arpctl.util.fieldtypes import first_misfit
from arpctl.util.fsutil import read_json
from arpctl.util.jsonl import read_jsonl

CONFIG = "config.json"
STAGES = ("tokenizer", "policy")
EVAL_FILE = "eval.jsonl"  # one summary per evaluation during training
# the weights of due epochs whose evaluation (in the background, evaluate/background.py) has not landed
PENDING_DIR = "eval-pending"
_SNAPSHOT = re.compile(r"epoch-(\d+)\.pt")


def snapshot_path(run_dir: Path, epoch: int) -> Path:
    return Path(run_dir) / PENDING_DIR / f"epoch-{epoch:06d}.pt"


def pending_epochs(run_dir: Path) -> list[int]:
    """Epochs whose weights wait for their evaluation, oldest first."""
    folder = Path(run_dir) / PENDING_DIR
    found = (_SNAPSHOT.fullmatch(p.name) for p in folder.iterdir()) if folder.is_dir() else ()
    return sorted(int(m.group(1)) for m in found if m)


def read_run_config(run_dir: Path) -> tuple[RunConfig, DatasetMeta, dict]:
    """(config, dataset meta, the whole config.json document) of a run folder."""
    path = Path(run_dir) / CONFIG
    if not path.is_file():
        raise ArpctlError(f"{run_dir}: not an arpctl run (no {CONFIG})")
    doc = read_json(path)
    for key in ("config", "dataset_meta"):
        if not isinstance(doc, dict) or not isinstance(doc.get(key), dict):
            raise ArpctlError(f"{path}: field '{key}' missing (not an arpctl run config)")
    try:
        cfg = from_dict(RunConfig, doc["config"])
        cfg.validate()
    except ConfigError as err:
        raise ArpctlError(f"{path}: config.{err.key}: {err.problem}") from None
    return cfg, _dataset_meta(doc["dataset_meta"], path), doc


def _dataset_meta(fields: dict, path: Path) -> DatasetMeta:
    """The run's DatasetMeta, checked: the networks are built from these sizes and statistics."""
    try:
        meta = DatasetMeta(**fields)
    except TypeError as err:  # a field missing or unknown
        raise ArpctlError(f"{path}: dataset_meta: {str(err).split('__init__() ')[-1]}") from None
    misfit = first_misfit(meta)
    if misfit is not None:
        raise ArpctlError(f"{path}: dataset_meta.{misfit[0]}: expected {misfit[1]}, "
                          f"got {getattr(meta, misfit[0])!r}")
    lengths = {"action_low": meta.action_dim, "action_high": meta.action_dim,
               "state_mean": meta.state_dim, "state_std": meta.state_dim}
    if meta.action_dim < 1 or meta.state_dim < 0:
        raise ArpctlError(f"{path}: dataset_meta: action_dim {meta.action_dim} / state_dim {meta.state_dim} "
                          "out of range")
    for key, length in lengths.items():
        values = getattr(meta, key)
        if len(values) != length or not all(math.isfinite(v) for v in values):
            raise ArpctlError(f"{path}: dataset_meta.{key}: expected {length} finite numbers "
                              f"(the action/state dim), got {values!r}")
    if not (math.isfinite(meta.fps) and meta.fps > 0):
        raise ArpctlError(f"{path}: dataset_meta.fps: expected a number > 0, got {meta.fps!r}")
    return meta


def stage_done(run_dir: Path, stage: str) -> bool:
    state = stage_state(Path(run_dir) / stage)
    return bool(state and state.get("done"))


def top5_score(success_rates: list[float]) -> float:
    """The paper's Meta-World score: the mean of the best five success rates seen over training."""
    best = sorted(success_rates, reverse=True)[:5]
    return float(np.mean(best)) if best else 0.0


def load_tokenizer(run_dir: Path, cfg: RunConfig, meta: DatasetMeta) -> SkillModel:
    model = SkillModel(cfg, meta)
    load_stage(run_dir / "tokenizer", model, None)
    return model.eval()


def load_policy(run_dir: Path, cfg: RunConfig, meta: DatasetMeta) -> torch.nn.Module:
    policy = build_policy(cfg, meta)
    load_stage(run_dir / "policy", policy, None)
    return policy.eval()


def describe_run(run_dir: Path) -> dict:
    run_dir = Path(run_dir)
    cfg, meta, doc = read_run_config(run_dir)
    stages = {}
    for stage in STAGES:
        if stage == "tokenizer" and cfg.policy == "bc":
            continue  # the BC baseline has no Stage I
        state = stage_state(run_dir / stage)
        stages[stage] = ({"status": "not started"} if state is None else
                         {"status": "done" if state.get("done") else "interrupted",
                          "epoch": state["epoch"], "step": state["step"], "last_metrics": state.get("metrics", {})})
    evals = read_jsonl(run_dir / EVAL_FILE, bad_lines="skip")  # a line cut by a crash mid-write
    return {"run": str(run_dir), "dataset": doc.get("dataset"), "arpctl_version": doc.get("arpctl_version"),
            "config": doc["config"], "dataset_meta": {k: v for k, v in doc["dataset_meta"].items()
                                                      if k in ("action_dim", "state_dim", "cameras", "image_shape",
                                                               "tasks", "fps")},
            "stages": stages,
            "evaluations": {"count": len(evals), "pending": pending_epochs(run_dir),
                            "last_success_rate": evals[-1]["success_rate"] if evals else None,
                            "score_top5": top5_score([e["success_rate"] for e in evals]) if evals else None}}


def format_run(summary: dict) -> str:
    """The human view of describe_run(): one line per stage, then the Meta-World score."""
    cfg = summary["config"]
    if cfg.get("policy", "arp") == "bc":
        what = "plain BC baseline (no tokenizer)"
    else:
        what = (f"{cfg['tokenizer']['quantizer']} tokenizer, {cfg['tokenizer']['decoder']} decoder, "
                f"align weight {cfg['align']['weight']}, head {cfg['head']['name']}")
    lines = [f"{summary['run']}: {what}; dataset {summary['dataset']}"]
    for stage, info in summary["stages"].items():
        metrics = info.get("last_metrics", {})
        shown = ", ".join(f"{k}={v:.4g}" for k, v in metrics.items()
                          if isinstance(v, float) and k.startswith(("val/", "success", "score")))
        lines.append(f"  {stage}: {info['status']}" + (f" (epoch {info['epoch']}) {shown}" if "epoch" in info else ""))
    evals = summary["evaluations"]
    if evals["count"]:
        lines.append(f"  meta-world: {evals['count']} evaluations, last success {evals['last_success_rate']:.1%}, "
                     f"top-5 score {evals['score_top5']:.1%}")
    if evals.get("pending"):
        lines.append(f"  meta-world: the evaluations of epochs {', '.join(map(str, evals['pending']))} have not run "
                     "(the run was stopped); --resume runs them")
    return "\n".join(lines)
