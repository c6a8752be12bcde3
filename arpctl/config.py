"""Configs are dataclasses: defaults here, CLI flags and `--set key=value` on top, JSON in the run folder.

The defaults are CPU-sized (a 2-core laptop trains them in minutes); QueST's sizes are one
`--set` away (see README, "Model sizes").
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

from arpctl.util.errors import UsageError


@dataclass
class TokenizerConfig:
    action_dim: int = 4
    horizon: int = 32                 # H, actions per chunk
    downsample: int = 4               # H // downsample tokens per chunk
    width: int = 128                  # QueST: 256
    encoder_layers: int = 2
    decoder_layers: int = 2           # QueST: 4
    heads: int = 4
    conv_kernels: tuple[int, ...] = (5, 3, 3)
    conv_strides: tuple[int, ...] = (2, 2, 1)
    dropout: float = 0.0
    quantizer: str = "fsq"            # fsq | vq | lfq
    fsq_levels: tuple[int, ...] = (8, 5, 5, 5)
    vq_codebook_size: int = 1024
    vq_dim: int = 64
    vq_commitment: float = 1.0
    vq_decay: float = 0.8
    lfq_bits: int = 10
    lfq_entropy_weight: float = 0.1
    lfq_inv_temperature: float = 100.0
    decoder: str = "state-independent"  # state-independent | obs-cond
    obs_dim: int = 0                  # obs embedding size the obs-cond decoder receives

    def validate(self) -> None:
        if self.quantizer not in ("fsq", "vq", "lfq"):
            raise UsageError(f"--quantizer: expected fsq, vq or lfq, got {self.quantizer!r}")
        if self.decoder not in ("state-independent", "obs-cond"):
            raise UsageError(f"--decoder: expected state-independent or obs-cond, got {self.decoder!r}")
        if any(level < 2 for level in self.fsq_levels):
            raise UsageError(f"--fsq-levels: every level must be >= 2, got {list(self.fsq_levels)}")
        if self.horizon % self.downsample:
            raise UsageError(f"--horizon {self.horizon} is not divisible by the downsample factor {self.downsample}")
        total_stride = 1
        for s in self.conv_strides:
            total_stride *= s
        if total_stride != self.downsample:
            raise UsageError(f"conv_strides {list(self.conv_strides)} multiply to {total_stride}, "
                             f"expected the downsample factor {self.downsample}")
        if self.width % self.heads:
            raise UsageError(f"width {self.width} is not divisible by heads {self.heads}")


@dataclass
class VisionConfig:
    channels: tuple[int, ...] = (16, 32, 64, 64)   # a small from-scratch CNN
    visual_dim: int = 128             # per-camera embedding
    state_dim_hidden: int = 64        # proprio MLP width
    shift_pixels: int = 4             # random-shift augmentation (QueST/DrQ: 4 px at 128)
    color_jitter: float = 0.1
    shared_cameras: bool = True       # one CNN for every camera


@dataclass
class AlignConfig:
    weight: float = 1.0               # lambda; 0 turns alignment off
    temperature: float = 0.1          # tau
    proj_dim: int = 64


@dataclass
class PriorConfig:
    dim: int = 128                    # QueST: 384
    layers: int = 2                   # QueST: 6
    heads: int = 4                    # QueST: 6
    dropout: float = 0.1
    top_k: int = 0                    # 0 = greedy decoding at inference
    temperature: float = 1.0


@dataclass
class HeadConfig:
    name: str = "irh"                 # none | mlp | irh | ddpm | flow
    hidden: int = 256
    layers: int = 3
    irh_steps: int = 2
    rho_fix: float = 0.9              # MIP's t*
    sigma: float = 1.0
    step_weights: str = "uniform"     # uniform | mip (1/t*^2, 1/(1-t*)^2)
    ddpm_train_steps: int = 100
    ddpm_infer_steps: int = 100
    flow_steps: int = 10
    lambda_k: float = 1.0             # logistic warm-up lambda(n) = 1/(1+exp(-k(n-t0)))
    lambda_t0: float = 5.0
    # the base chunk the head learns to refine: decoded from the teacher-forced argmax tokens, from
    # greedily generated tokens (the base it refines at inference), or half of each per batch
    base: str = "teacher"             # teacher | generated | mixed

    def validate(self) -> None:
        if self.name not in ("none", "mlp", "irh", "ddpm", "flow"):
            raise UsageError(f"--head: expected none, mlp, irh, ddpm or flow, got {self.name!r}")
        if self.irh_steps < 1:
            raise UsageError(f"--irh-steps: expected >= 1, got {self.irh_steps}")
        if self.base not in ("teacher", "generated", "mixed"):
            raise UsageError(f"--head-base: expected teacher, generated or mixed, got {self.base!r}")
        if not 0.0 <= self.rho_fix < 1.0:
            raise UsageError(f"rho_fix: expected 0 <= rho_fix < 1, got {self.rho_fix}")


@dataclass
class TrainConfig:
    seed: int = 0
    history: int = 1                  # h observation frames
    batch_size: int = 64
    # 10 demos make ~10 steps an epoch: these budgets are ~1,000 steps a stage (measured: 80 Stage I
    # epochs halve the reconstruction error of 20; Stage II at lr 1e-3 for 100 epochs refines, 3e-4 for 30 did not)
    tokenizer_epochs: int = 100
    policy_epochs: int = 100
    # Stage I at 1e-3 saturated FSQ's tanh within the first epoch on reach-v3: every chunk one code
    # (perplexity 1.0, reconstruction no better than the mean action). 3e-4: perplexity 13, L1 0.032;
    # 1e-4 (QueST's): perplexity 32, L1 0.025 after 30 epochs (measured, same data)
    lr: float = 1e-4
    policy_lr: float = 1e-3
    weight_decay: float = 1e-4
    min_lr_ratio: float = 0.1         # cosine to lr * ratio
    grad_clip: float = 1.0
    val_episodes: int = 1             # episodes held out for validation metrics
    freeze_vision: bool = False       # Stage II: freeze the aligned vision encoder
    # auto: bfloat16 autocast where the hardware computes it natively, else float32 (CPU) or
    # float16 + grad scaler (CUDA); see arpctl/train/devices.py. Configs before it held `bf16: bool`.
    precision: str = "auto"           # auto | bf16 | fp16 | fp32
    threads: int = 0                  # 0 = torch default
    steps_per_epoch: int = 0          # 0 = one pass over the training samples
    eval_every: int = 0               # epochs between Meta-World evaluations (0 = off)
    eval_episodes: int = 20
    eval_task: str = ""
    # actions executed per chunk before re-planning (QueST: 8; measured on drawer-open-v3, same 20
    # seeds, same run: 4 succeeded 75%, 8 succeeded 50%: closing the loop sooner corrects drift)
    execute_steps: int = 4

    def validate(self) -> None:
        if self.precision not in PRECISIONS:
            raise UsageError(f"--precision: expected {', '.join(PRECISIONS)}, got {self.precision!r}")

    @staticmethod
    def upgrade(data: dict) -> dict:
        """Read a config written before `precision` existed (`bf16: true|false`).

        `true` was the default every run wrote, meant as "the fast path", so it reads as auto
        (bf16 exactly where the hardware has it); `false` came from --no-bf16 and reads as fp32.
        """
        if "bf16" not in data:
            return data
        data = dict(data)
        old = data.pop("bf16")
        data.setdefault("precision", "auto" if old is True else legacy_bf16(old))
        return data


PRECISIONS = ("auto", "bf16", "fp16", "fp32")


def legacy_bf16(value) -> str:
    """`--set train.bf16=V`, the key before train.precision: true -> bf16, false -> fp32, auto -> auto."""
    if isinstance(value, bool):
        return "bf16" if value else "fp32"
    if value == "auto":
        return "auto"
    raise UsageError(f"train.bf16: expected true, false or auto, got {value!r}")


POLICIES = ("arp", "bc")


@dataclass
class RunConfig:
    dataset: str = ""
    policy: str = "arp"               # arp | bc (the plain behaviour-cloning baseline: no tokenizer)
    stage: str = "all"                # tokenizer | policy | all
    tokenizer: TokenizerConfig = field(default_factory=TokenizerConfig)
    vision: VisionConfig = field(default_factory=VisionConfig)
    align: AlignConfig = field(default_factory=AlignConfig)
    prior: PriorConfig = field(default_factory=PriorConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def validate(self) -> None:
        self.tokenizer.validate()
        self.head.validate()
        self.train.validate()
        if self.stage not in ("tokenizer", "policy", "all"):
            raise UsageError(f"--stage: expected tokenizer, policy or all, got {self.stage!r}")
        if self.policy not in POLICIES:
            raise UsageError(f"--policy: expected {' or '.join(POLICIES)}, got {self.policy!r}")
        if self.policy == "bc" and self.stage == "tokenizer":
            raise UsageError("--policy bc has no tokenizer: --stage tokenizer does not apply")
        if self.train.execute_steps > self.tokenizer.horizon:
            raise UsageError(f"--execute-steps {self.train.execute_steps} exceeds the chunk length "
                             f"{self.tokenizer.horizon}")


# `arpctl train` flag (argparse dest) -> (config section, key); the command gives them None defaults,
# which mean "not given" (so --resume can tell what changed)
FLAGS = {
    "quantizer": ("tokenizer", "quantizer"), "fsq_levels": ("tokenizer", "fsq_levels"),
    "vq_codebook_size": ("tokenizer", "vq_codebook_size"), "vq_commitment": ("tokenizer", "vq_commitment"),
    "lfq_bits": ("tokenizer", "lfq_bits"), "lfq_entropy_weight": ("tokenizer", "lfq_entropy_weight"),
    "decoder": ("tokenizer", "decoder"), "horizon": ("tokenizer", "horizon"),
    "downsample": ("tokenizer", "downsample"),
    "align_weight": ("align", "weight"), "align_temperature": ("align", "temperature"),
    "head": ("head", "name"), "irh_steps": ("head", "irh_steps"), "rho_fix": ("head", "rho_fix"),
    "ddpm_steps": ("head", "ddpm_infer_steps"), "flow_steps": ("head", "flow_steps"),
    "lambda_k": ("head", "lambda_k"), "lambda_t0": ("head", "lambda_t0"), "head_base": ("head", "base"),
    "top_k": ("prior", "top_k"), "temperature": ("prior", "temperature"),
    "history": ("train", "history"), "batch_size": ("train", "batch_size"), "seed": ("train", "seed"),
    "tokenizer_epochs": ("train", "tokenizer_epochs"), "policy_epochs": ("train", "policy_epochs"),
    "lr": ("train", "lr"), "policy_lr": ("train", "policy_lr"), "val_episodes": ("train", "val_episodes"),
    "steps_per_epoch": ("train", "steps_per_epoch"), "threads": ("train", "threads"),
    "eval_every": ("train", "eval_every"), "eval_episodes": ("train", "eval_episodes"),
    "eval_task": ("train", "eval_task"), "execute_steps": ("train", "execute_steps"),
    "precision": ("train", "precision"),
}
# options that may change when a run is resumed: they do not change what is learned
# (the precision changes how fast, and the last float digits)
RESUMABLE = {"train.eval_every", "train.eval_episodes", "train.threads", "train.precision"}


def to_dict(cfg: Any) -> dict:
    return dataclasses.asdict(cfg)


def from_dict(cls, data: dict):
    """Rebuild a (nested) config dataclass; unknown keys are an error, tuples come back as tuples."""
    kwargs = {}
    if hasattr(cls, "upgrade"):
        data = cls.upgrade(data)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key, value in data.items():
        if key not in fields:
            raise UsageError(f"config: unknown key {cls.__name__}.{key}")
        default = getattr(cls(), key)
        if dataclasses.is_dataclass(default):
            value = from_dict(type(default), value)
        elif isinstance(default, tuple):
            value = tuple(value)
        kwargs[key] = value
    return cls(**kwargs)


def apply_override(cfg: Any, assignment: str) -> None:
    """Apply `section.key=value` (value parsed as JSON when it can be, else a string)."""
    if "=" not in assignment:
        raise UsageError(f"--set {assignment!r}: expected section.key=value")
    path, raw = assignment.split("=", 1)
    if path == "train.bf16":  # the key before train.precision
        try:
            raw = legacy_bf16(json.loads(raw) if raw != "auto" else raw)
        except (json.JSONDecodeError, UsageError):
            raise UsageError(f"--set {assignment!r}: expected true, false or auto") from None
        path = "train.precision"
    target = cfg
    parts = path.split(".")
    for part in parts[:-1]:
        if not hasattr(target, part) or not dataclasses.is_dataclass(getattr(target, part)):
            raise UsageError(f"--set {assignment!r}: no config section {part!r}")
        target = getattr(target, part)
    key = parts[-1]
    if not hasattr(target, key) or dataclasses.is_dataclass(getattr(target, key)):
        raise UsageError(f"--set {assignment!r}: no config key {path!r}")
    current = getattr(target, key)
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    if isinstance(current, bool):
        if not isinstance(value, bool):
            raise UsageError(f"--set {path}: expected true or false, got {raw!r}")
    elif isinstance(current, tuple):
        if isinstance(value, int):
            value = [value]
        if not isinstance(value, list):
            raise UsageError(f"--set {path}: expected a list like [8,5,5,5], got {raw!r}")
        value = tuple(value)
    elif isinstance(current, (int, float)) and not isinstance(current, bool):
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise UsageError(f"--set {path}: expected a number, got {raw!r}")
        value = type(current)(value) if isinstance(current, float) or float(value).is_integer() else value
    elif isinstance(current, str):
        value = raw
    setattr(target, key, value)
