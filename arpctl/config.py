"""Configs are dataclasses: defaults here, a named preset, CLI flags and `--set key=value` on top,
JSON in the run folder.

The defaults (`--preset cpu`) are CPU-sized: a 2-core laptop trains them in minutes. `--preset quest`
and `--preset paper` are the sizes of QueST and of the ARP paper (see PRESETS).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

from arpctl.util.errors import UsageError
from arpctl.util.fieldtypes import first_misfit


class ConfigError(UsageError):
    """A config value of the wrong type or out of its range; `key` is its `section.key`."""

    def __init__(self, key: str, problem: str):
        self.key, self.problem = key, problem
        flag = FLAG_OF.get(key)
        super().__init__(f"--{flag} ({key}): {problem}" if flag else f"{key}: {problem}")


@dataclass(frozen=True)
class Range:
    """low <= value (< when low_open), value <= high (< when high_open); floats must be finite."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False

    def ok(self, value) -> bool:
        if isinstance(value, (tuple, list)):
            return len(value) > 0 and all(self.ok(v) for v in value)
        if isinstance(value, float) and not math.isfinite(value):
            return False
        if self.low is not None and (value <= self.low if self.low_open else value < self.low):
            return False
        return self.high is None or (value < self.high if self.high_open else value <= self.high)

    def text(self) -> str:
        if self.low is None and self.high is None:
            return "a finite number"
        if self.low is not None and self.high is not None:
            return f"in {'(' if self.low_open else '['}{self.low:g}, {self.high:g}{')' if self.high_open else ']'}"
        if self.low is not None:
            return f"{'>' if self.low_open else '>='} {self.low:g}"
        return f"{'<' if self.high_open else '<='} {self.high:g}"


@dataclass(frozen=True)
class Choice:
    values: tuple[str, ...]

    def ok(self, value) -> bool:
        return value in self.values

    def text(self) -> str:
        return "one of " + ", ".join(self.values)


POSITIVE, NON_NEGATIVE, FRACTION = Range(1), Range(0), Range(0.0, 1.0, high_open=True)
ABOVE_ZERO = Range(0.0, low_open=True)


def check_section(cfg) -> None:
    """Types first (a string where an int belongs), then each field's range (cfg.RANGES)."""
    prefix = f"{cfg.SECTION}." if cfg.SECTION else ""
    misfit = first_misfit(cfg)
    if misfit is not None:
        name, expected = misfit
        raise ConfigError(prefix + name, f"expected {expected}, got {getattr(cfg, name)!r}")
    for name, allowed in cfg.RANGES.items():
        value = getattr(cfg, name)
        if not allowed.ok(value):
            what = allowed.text()
            if isinstance(value, (tuple, list)) and isinstance(allowed, Range):
                what = "every value " + what
            elif isinstance(value, float) and not math.isfinite(value) and allowed != Range():
                what = "a finite number " + what
            raise ConfigError(prefix + name, f"expected {what}, got {_shown(value)}")


def _shown(value) -> str:
    return repr(list(value)) if isinstance(value, tuple) else repr(value)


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

    SECTION: ClassVar[str] = "tokenizer"
    RANGES: ClassVar[dict] = {
        "action_dim": POSITIVE, "horizon": POSITIVE, "downsample": POSITIVE, "width": POSITIVE,
        "encoder_layers": NON_NEGATIVE, "decoder_layers": POSITIVE, "heads": POSITIVE,
        "conv_kernels": POSITIVE, "conv_strides": POSITIVE, "dropout": FRACTION,
        "quantizer": Choice(("fsq", "vq", "lfq")), "fsq_levels": Range(2), "vq_codebook_size": Range(2),
        "vq_dim": POSITIVE, "vq_commitment": Range(0.0), "vq_decay": Range(0.0, 1.0), "lfq_bits": POSITIVE,
        "lfq_entropy_weight": Range(0.0), "lfq_inv_temperature": ABOVE_ZERO,
        "decoder": Choice(("state-independent", "obs-cond")), "obs_dim": NON_NEGATIVE,
    }

    def validate(self) -> None:
        check_section(self)
        if self.horizon % self.downsample:
            raise ConfigError("tokenizer.horizon", f"{self.horizon} is not divisible by the downsample "
                                                   f"factor {self.downsample}")
        if len(self.conv_kernels) != len(self.conv_strides):
            raise ConfigError("tokenizer.conv_kernels", f"{list(self.conv_kernels)} and conv_strides "
                                                        f"{list(self.conv_strides)} must have the same length")
        if math.prod(self.conv_strides) != self.downsample:
            raise ConfigError("tokenizer.conv_strides", f"{list(self.conv_strides)} multiply to "
                              f"{math.prod(self.conv_strides)}, expected the downsample factor {self.downsample}")
        if any(k < s for k, s in zip(self.conv_kernels, self.conv_strides)):
            raise ConfigError("tokenizer.conv_kernels", f"{list(self.conv_kernels)}: a kernel smaller than its "
                              f"stride ({list(self.conv_strides)}) would skip actions")
        if self.width % self.heads:
            raise ConfigError("tokenizer.width", f"{self.width} is not divisible by heads {self.heads}")


@dataclass
class VisionConfig:
    channels: tuple[int, ...] = (16, 32, 64, 64)   # a small from-scratch CNN
    visual_dim: int = 128             # per-camera embedding
    state_dim_hidden: int = 64        # proprio MLP width
    shift_pixels: int = 4             # random-shift augmentation (QueST/DrQ: 4 px at 128)
    color_jitter: float = 0.1
    shared_cameras: bool = True       # one CNN for every camera
    # relu/silu make a CNN training step ~1.6x faster than mish here (benchmarks/vision_speed.py), but
    # ARP with a relu CNN scored 0% at its first three evaluations on button-press-topdown-v3 where
    # mish scored 65-75% (same data and Stage II code). silu minus mish, ARP top-5 on button-press and
    # drawer-open, fp32 and bf16 runs: +18, -1, -8, -18 points (mean -2): mish stays
    activation: str = "mish"          # mish | relu | silu
    # Training: the share of samples whose proprio tokens are zeroed. With 10 demos a policy can copy the
    # state (the previous hand position in it gives the velocity) and ignore the camera; reach-v3 scored
    # near blind. At 0.5, same data, seed and tokenizer: reach ARP 36% / BC 39% against 22% / 17%,
    # sweep-into 22% / 13% against 12% / 12%, assembly 41% / 62% against 44% / 23%; Easy tasks unchanged
    state_dropout: float = 0.5
    # Where the keypoints (a spatial softmax) are read: 0 = over the last map's own features, as
    # before; N > 0 = N learnt keypoint maps (a 1x1 conv, then a softmax with a learnt temperature)
    keypoints: int = 0
    keypoint_stage: int = -1          # the conv stage whose map they read (-1: the last)
    # CoordConv (Liu et al. 2018): two channels holding each pixel's (x, y) in [-1, 1] join the image
    # at the first conv, so a filter can respond to where a thing is as well as what it is
    coord_channels: bool = False

    SECTION: ClassVar[str] = "vision"
    RANGES: ClassVar[dict] = {"channels": POSITIVE, "visual_dim": POSITIVE, "state_dim_hidden": POSITIVE,
                              "shift_pixels": NON_NEGATIVE, "color_jitter": Range(0.0),
                              "activation": Choice(("relu", "silu", "mish")),
                              "state_dropout": FRACTION, "keypoints": NON_NEGATIVE}

    def validate(self) -> None:
        check_section(self)
        if not -len(self.channels) <= self.keypoint_stage < len(self.channels):
            raise ConfigError("vision.keypoint_stage", f"expected a stage index in [{-len(self.channels)}, "
                                                       f"{len(self.channels) - 1}], got {self.keypoint_stage}")

    @staticmethod
    def upgrade(data: dict) -> dict:
        """A config written before `activation` existed had a Mish CNN, one written before
        `state_dropout` trained with every state, one written before `keypoints` read its keypoints
        from the last map's features, and one written before `coord_channels` saw the image alone: each
        loads (and resumes) so whatever the default."""
        return {"activation": "mish", "state_dropout": 0.0, "keypoints": 0, "keypoint_stage": -1,
                "coord_channels": False, **data}


@dataclass
class AlignConfig:
    weight: float = 1.0               # lambda; 0 turns alignment off
    temperature: float = 0.1          # tau
    proj_dim: int = 64

    SECTION: ClassVar[str] = "align"
    RANGES: ClassVar[dict] = {"weight": Range(0.0), "temperature": ABOVE_ZERO, "proj_dim": POSITIVE}

    def validate(self) -> None:
        check_section(self)


@dataclass
class PriorConfig:
    dim: int = 128                    # QueST: 384
    layers: int = 2                   # QueST: 6
    heads: int = 4                    # QueST: 6
    # QueST's 0.1. With every state in training the prior learnt its 10 demos' tokens by heart, and
    # 0.3 won (sweep-into 27% against 8%, assembly 57% / 72% against 29% / 42%). With the state
    # dropout (vision.state_dropout 0.5) that job is done, and 0.1 wins back, same Stage I, data and
    # seed: assembly 61% against 41%, sweep-into 25% against 22%, reach 34% against 36%, the Easy
    # pair 100% as at 0.3, and a lower held-out action error on all five (CHANGELOG)
    dropout: float = 0.1
    # the BC baseline's transformer has the prior's size, and its own dropout: at 0.3 it did not gain (-4,
    # -11 and 0 points on the prior's 0.3 pairs), so the baseline keeps 0.1
    bc_dropout: float = 0.1
    top_k: int = 0                    # 0 = greedy decoding at inference
    temperature: float = 1.0
    # Cross-entropy treats every wrong code alike, though a code one quantizer level off decodes to
    # nearly the same actions. > 0: the target is a Gaussian over the codes, this wide in neighbour
    # steps (Quantizer.neighbour_grid), so the prior learns which codes lie near the demo's; 0: one-hot.
    # At 0.5 a code one level off weighs e^-2 of the demo's
    code_smoothing: float = 0.5
    # the chunk is decoded from the generated codes (argmax), or from each token's expected code under
    # the prior's distribution (expected: between grid points where the prior is unsure); the head's
    # base in training is decoded the same way (with top_k the fed-back tokens are sampled, the decoded
    # codes are still the expected ones). The two together, against one-hot + argmax, same Stage I,
    # data and seed: held-out executed-action error -8% reach, -19% sweep-into, -10%
    # button-press-topdown, -36% assembly; success 27 / 29 / 100 / 62% against 28 / 17 / 100 / 41%
    decode: str = "expected"          # argmax | expected

    SECTION: ClassVar[str] = "prior"
    RANGES: ClassVar[dict] = {"dim": POSITIVE, "layers": POSITIVE, "heads": POSITIVE, "dropout": FRACTION,
                              "bc_dropout": FRACTION, "top_k": NON_NEGATIVE, "temperature": Range(0.0),
                              "code_smoothing": Range(0.0), "decode": Choice(("argmax", "expected"))}

    def validate(self) -> None:
        check_section(self)
        if self.dim % self.heads:
            raise ConfigError("prior.heads", f"prior.dim {self.dim} is not divisible by {self.heads} heads")

    @staticmethod
    def upgrade(data: dict) -> dict:
        """A config written before `bc_dropout` existed gave BC the prior's dropout, and one written
        before `code_smoothing` and `decode` trained on one-hot targets and decoded argmax codes: each
        loads (and resumes) so."""
        if "dropout" in data and "bc_dropout" not in data:
            data = {**data, "bc_dropout": data["dropout"]}
        return {"code_smoothing": 0.0, "decode": "argmax", **data}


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
    # the base chunk the head learns to refine: decoded from the teacher-forced predictions, from the
    # greedy generation it refines at inference, or half of each per batch. With 10 demos the
    # teacher-forced base on the training demos is 2-5x closer than on unseen ones (the prior knows
    # every previous token), so the head learnt to fix small errors and left the large ones alone
    # (reach held out: refined 0.071 L1 against a base of 0.070). Generated, same Stage I, data and
    # seed: sweep-into 53% against 29%, assembly 76% against 62%, reach 31% against 27% (CHANGELOG)
    base: str = "generated"           # teacher | generated | mixed
    # the fraction of those base tokens replaced by a neighbouring code (Quantizer.near_miss), so the
    # head also learns to correct the near-miss tokens the prior predicts on unseen observations
    token_noise: float = 0.0
    # How the head's loss weighs against the prior's. "chunk", the paper's: both are sums over a chunk
    # (cross-entropy over its N tokens, squared error over its H x d actions; Eq. L_prior, Alg. 1),
    # computed as mean CE + lambda * (H * d / N) * mean squared error, so the learning rate and the
    # clipping see the per-token scale. "mean" (0.1.0): both per element, which gave the head 1/16
    # of the paper's weight (H=32, d=4, N=8) and left the shared encoder trained by the tokens alone.
    reduction: str = "chunk"          # chunk | mean
    # The irh and mlp heads' error on the residual: the paper's squared error, or the absolute error
    # ACT and the BC baseline regress with. ddpm and flow keep the squared error their samplers assume.
    loss: str = "mse"                 # mse | l1

    SECTION: ClassVar[str] = "head"
    RANGES: ClassVar[dict] = {
        "name": Choice(("none", "mlp", "irh", "ddpm", "flow")), "hidden": POSITIVE, "layers": POSITIVE,
        "irh_steps": POSITIVE, "rho_fix": FRACTION, "sigma": ABOVE_ZERO, "step_weights": Choice(("uniform", "mip")),
        "ddpm_train_steps": POSITIVE, "ddpm_infer_steps": POSITIVE, "flow_steps": POSITIVE,
        "lambda_k": Range(0.0), "lambda_t0": Range(), "base": Choice(("teacher", "generated", "mixed")),
        "token_noise": FRACTION, "reduction": Choice(("chunk", "mean")), "loss": Choice(("mse", "l1")),
    }

    def validate(self) -> None:
        check_section(self)
        if self.ddpm_infer_steps > self.ddpm_train_steps:
            raise ConfigError("head.ddpm_infer_steps", f"expected at most head.ddpm_train_steps "
                                                       f"({self.ddpm_train_steps}), got {self.ddpm_infer_steps}")

    @staticmethod
    def upgrade(data: dict) -> dict:
        """A config written before `reduction` existed trained with per-element means, and one written
        before `base` on teacher-forced bases: each resumes so."""
        data = {"base": "teacher", **data}
        return data if "reduction" in data else {**data, "reduction": "mean"}


PRECISIONS = ("auto", "bf16", "fp16", "fp32")
EVAL_ASYNC = ("auto", "on", "off")


@dataclass
class TrainConfig:
    seed: int = 0
    history: int = 1                  # h observation frames
    batch_size: int = 64
    # 10 demos make ~11 steps an epoch (measured: 80 Stage I epochs halve the reconstruction error of
    # 20; Stage II at lr 1e-3 for 100 epochs refines, 3e-4 for 30 did not). Stage II at 300 epochs
    # (~3,300 steps) against 100, same tokenizers, seed 0: ARP 95% against 82% on button-press-topdown,
    # the plain BC baseline 81% against 73% (and 86% against 79% on drawer-open); every held-out
    # action error fell, on both seeds measured (CHANGELOG; BC gained the most). Stage I at 300
    # epochs against 100 (8-14 steps an epoch; its reconstruction was still falling fast at 100):
    # assembly 29% / 42% against 18% / 34% (seeds 0 / 1), sweep-into 8% against 4% (CHANGELOG)
    tokenizer_epochs: int = 300
    policy_epochs: int = 300
    # Stage I at 1e-3 saturated FSQ's tanh within the first epoch on reach-v3: every chunk one code
    # (perplexity 1.0, reconstruction no better than the mean action). 3e-4: perplexity 13, L1 0.032;
    # 1e-4 (QueST's): perplexity 32, L1 0.025 after 30 epochs (measured, same data)
    lr: float = 1e-4
    policy_lr: float = 1e-3
    weight_decay: float = 1e-4        # Stage I's
    policy_weight_decay: float = 1e-4  # Stage II's (ARP's prior and head, or BC)
    # Stage II acts with an exponential moving average of its weights at this per-step decay (0 = the
    # last step's weights). 0.995 against 0, 3 seeds: ARP -3.7 / +0.7 / +0.7 points on reach, sweep-into
    # and assembly, BC lower on all three (CHANGELOG); see arpctl/train/ema.py
    policy_ema: float = 0.0
    min_lr_ratio: float = 0.1         # cosine to lr * ratio
    grad_clip: float = 1.0
    val_episodes: int = 1             # episodes held out for validation metrics
    freeze_vision: bool = False       # Stage II: freeze the aligned vision encoder
    # auto: bfloat16 autocast where the hardware computes it natively, else float32 (CPU) or
    # float16 + grad scaler (CUDA); see arpctl/train/devices.py. Configs before it held `bf16: bool`.
    precision: str = "auto"           # auto | bf16 | fp16 | fp32
    device: str = "auto"              # auto (cuda when there is one) | cpu | cuda | cuda:N
    threads: int = 0                  # 0 = torch default
    steps_per_epoch: int = 0          # 0 = one pass over the training samples
    eval_every: int = 0               # epochs between Meta-World evaluations (0 = off)
    eval_episodes: int = 20
    eval_task: str = ""
    eval_workers: int = 0             # simulator processes for evaluation (0 or 1 = in this process)
    # evaluations during training in a process of their own while training goes on (evaluate/background.py):
    # auto = on a CPU with a spare core for them (at least twice `threads` cores), one simulator, no torchrun
    eval_async: str = "auto"          # auto | on | off
    # actions executed per chunk before re-planning (QueST: 8; measured on drawer-open-v3, same 20
    # seeds, same run: 4 succeeded 75%, 8 succeeded 50%: closing the loop sooner corrects drift)
    execute_steps: int = 4

    SECTION: ClassVar[str] = "train"
    RANGES: ClassVar[dict] = {
        "seed": NON_NEGATIVE, "history": POSITIVE, "batch_size": POSITIVE, "tokenizer_epochs": POSITIVE,
        "policy_epochs": POSITIVE, "lr": ABOVE_ZERO, "policy_lr": ABOVE_ZERO, "weight_decay": Range(0.0),
        "policy_weight_decay": Range(0.0), "policy_ema": Range(0.0, 1.0, high_open=True),
        "min_lr_ratio": Range(0.0, 1.0), "grad_clip": Range(0.0), "val_episodes": NON_NEGATIVE,
        "precision": Choice(PRECISIONS), "threads": NON_NEGATIVE, "steps_per_epoch": NON_NEGATIVE,
        "eval_every": NON_NEGATIVE, "eval_episodes": POSITIVE, "execute_steps": POSITIVE,
        "eval_workers": NON_NEGATIVE, "eval_async": Choice(EVAL_ASYNC),
    }

    def validate(self) -> None:
        check_section(self)
        check_device_name(self.device)
        if self.eval_async == "on" and self.eval_workers > 1:
            # the background process is a daemon, which may not start simulator processes of its own
            raise ConfigError("train.eval_async", f"on cannot be combined with eval_workers {self.eval_workers} "
                                                  "(evaluate in the background on one simulator, or in workers here)")

    @staticmethod
    def upgrade(data: dict) -> dict:
        """Read a config written before `precision` existed (`bf16: true|false`), before Stage II
        had a weight decay of its own (both stages then used `weight_decay`), or before Stage II
        could average its weights (it acted with the last step's, `policy_ema` 0).

        `true` was the default every run wrote, meant as "the fast path", so it reads as auto
        (bf16 exactly where the hardware has it); `false` came from --no-bf16 and reads as fp32.
        """
        if "policy_weight_decay" not in data and "weight_decay" in data:
            data = {**data, "policy_weight_decay": data["weight_decay"]}
        data = {"policy_ema": 0.0, **data}
        if "bf16" not in data:
            return data
        data = dict(data)
        old = data.pop("bf16")
        data.setdefault("precision", "auto" if old is True else legacy_bf16(old))
        return data


DEVICES = ("auto", "cpu", "cuda")


def check_device_name(name: str) -> None:
    base, _, index = name.partition(":")
    if base not in DEVICES or (index and (base != "cuda" or not index.isdigit())):
        raise UsageError(f"--device: expected auto, cpu, cuda or cuda:N, got {name!r}")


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
    preset: str = "cpu"               # the named sizes the values started from (PRESETS)
    tokenizer: TokenizerConfig = field(default_factory=TokenizerConfig)
    vision: VisionConfig = field(default_factory=VisionConfig)
    align: AlignConfig = field(default_factory=AlignConfig)
    prior: PriorConfig = field(default_factory=PriorConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    SECTION: ClassVar[str] = ""  # its own keys are top-level: stage, policy
    RANGES: ClassVar[dict] = {"stage": Choice(("tokenizer", "policy", "all")), "policy": Choice(POLICIES)}

    def validate(self) -> None:
        """Every value's type and range, then what must agree across sections: UsageError (ConfigError)."""
        check_section(self)
        for section in (self.tokenizer, self.vision, self.align, self.prior, self.head, self.train):
            section.validate()
        if self.policy == "bc" and self.stage == "tokenizer":
            raise UsageError("--policy bc has no tokenizer: --stage tokenizer does not apply")
        if self.train.freeze_vision:
            self._check_there_is_a_vision_encoder_to_freeze()
        if self.train.execute_steps > self.tokenizer.horizon:
            raise ConfigError("train.execute_steps", f"{self.train.execute_steps} exceeds the chunk length "
                                                     f"(--horizon) {self.tokenizer.horizon}")

    @property
    def stage_one_trains_vision(self) -> bool:
        """Stage I trains a camera encoder only for alignment or the obs-cond decoder."""
        return self.align.weight > 0 or self.tokenizer.decoder == "obs-cond"

    def _check_there_is_a_vision_encoder_to_freeze(self) -> None:
        # without Stage I's encoder, Stage II's would start from random weights and, frozen, never learn
        if self.policy == "bc":
            raise UsageError("--freeze-vision: --policy bc has no Stage I vision encoder to freeze")
        if not self.stage_one_trains_vision:
            raise ConfigError("train.freeze_vision", "Stage I trains no vision encoder without alignment "
                                                     "(align.weight 0) or the obs-cond decoder: nothing to freeze")


# QueST's sizes (pairlab/QueST config/algo/quest.yaml, config/train_base.yaml; shared/REFERENCE.md),
# with the optimiser settings that go with them. The vision encoder is ours at ResNet-18's stage widths
# (QueST trains a ResNet-18 from scratch). How arpctl acts (re-plan every 4 actions, greedy tokens) stays.
_QUEST = {
    "tokenizer.width": 256, "tokenizer.encoder_layers": 2, "tokenizer.decoder_layers": 4, "tokenizer.heads": 4,
    "tokenizer.dropout": 0.1,
    "prior.dim": 384, "prior.layers": 6, "prior.heads": 6, "prior.dropout": 0.1,
    "vision.state_dropout": 0.0,  # QueST trains on every state
    "prior.code_smoothing": 0.0, "prior.decode": "argmax",  # QueST's one-hot cross-entropy, argmax codes
    "vision.channels": (64, 128, 256, 512), "vision.visual_dim": 256, "vision.state_dim_hidden": 128,
    "train.batch_size": 128, "train.lr": 1e-4, "train.policy_lr": 1e-4, "train.weight_decay": 1e-4,
    "train.policy_weight_decay": 1e-4,
    "train.min_lr_ratio": 0.1,
}
# `--preset NAME`: applied first, so flags and --set still override it; the name goes into config.json.
PRESETS: dict[str, dict[str, Any]] = {
    "cpu": {},          # the defaults above
    "quest": _QUEST,
    # The ARP paper states no model size, batch or learning rate; it builds on QueST, so its sizes
    # are QueST's. What it does state (FSQ [8,5,5,5], alignment, 2-step IRH) is the default anyway.
    "paper": dict(_QUEST),
}


def apply_preset(cfg: "RunConfig", name: str) -> None:
    if name not in PRESETS:
        raise UsageError(f"--preset: expected {', '.join(PRESETS)}, got {name!r}")
    cfg.preset = name
    for path, value in PRESETS[name].items():
        section, key = path.split(".")
        setattr(getattr(cfg, section), key, value)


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
    "token_noise": ("head", "token_noise"), "refine_reduction": ("head", "reduction"),
    "refine_loss": ("head", "loss"),
    "top_k": ("prior", "top_k"), "temperature": ("prior", "temperature"),
    "code_smoothing": ("prior", "code_smoothing"), "decode": ("prior", "decode"),
    "state_dropout": ("vision", "state_dropout"),
    "history": ("train", "history"), "batch_size": ("train", "batch_size"), "seed": ("train", "seed"),
    "tokenizer_epochs": ("train", "tokenizer_epochs"), "policy_epochs": ("train", "policy_epochs"),
    "lr": ("train", "lr"), "policy_lr": ("train", "policy_lr"),
    "policy_weight_decay": ("train", "policy_weight_decay"), "policy_ema": ("train", "policy_ema"),
    "val_episodes": ("train", "val_episodes"),
    "steps_per_epoch": ("train", "steps_per_epoch"), "threads": ("train", "threads"),
    "eval_every": ("train", "eval_every"), "eval_episodes": ("train", "eval_episodes"),
    "eval_task": ("train", "eval_task"), "execute_steps": ("train", "execute_steps"),
    "precision": ("train", "precision"), "device": ("train", "device"), "eval_workers": ("train", "eval_workers"),
    "eval_async": ("train", "eval_async"),
}
FLAG_OF = {f"{section}.{key}": flag.replace("_", "-") for flag, (section, key) in FLAGS.items()}
FLAG_OF.update({"stage": "stage", "policy": "policy"})
# options that may change when a run is resumed: they do not change what is learned
# (the device and the precision change how fast, and the last float digits)
RESUMABLE = {"train.eval_every", "train.eval_episodes", "train.threads", "train.precision", "train.device",
             "train.eval_workers", "train.eval_async"}


def to_dict(cfg: Any) -> dict:
    return dataclasses.asdict(cfg)


def from_dict(cls, data: dict, prefix: str = ""):
    """Rebuild a (nested) config dataclass; unknown keys are an error, tuples come back as tuples.

    Types and ranges are validate()'s job; this only refuses what cannot be a config at all.
    """
    if not isinstance(data, dict):
        raise ConfigError(prefix.rstrip(".") or "config", f"expected a JSON object, got {data!r}")
    kwargs = {}
    if hasattr(cls, "upgrade"):
        data = cls.upgrade(data)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key, value in data.items():
        if key not in fields:
            raise ConfigError(f"{prefix}{key}", "unknown key")
        default = getattr(cls(), key)
        if dataclasses.is_dataclass(default):
            value = from_dict(type(default), value, f"{prefix}{key}.")
        elif isinstance(default, tuple) and isinstance(value, list):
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
    elif isinstance(current, (int, float)):
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise UsageError(f"--set {path}: expected a number, got {raw!r}")
        if isinstance(current, int) and not float(value).is_integer():
            raise UsageError(f"--set {path}: expected an integer, got {raw!r}")
        value = type(current)(value)
    elif isinstance(current, str):
        value = raw
    setattr(target, key, value)
