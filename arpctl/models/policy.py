"""The two trainable bundles: Stage I (`SkillModel`) and Stage II (`ARPPolicy`).

Both see batches from `ChunkDataset.batch()` converted by `to_tensors`. Actions are normalised
to [-1, 1] per dimension (dataset min/max), states to zero mean / unit std; the statistics live
in the weights (`Normalizer` buffers), so a checkpoint is self-contained.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
import torch.nn as nn

from arpctl.config import RunConfig
from arpctl.data.meta import DatasetMeta
from arpctl.heads import build_head
from arpctl.models.alignment import Alignment
from arpctl.models.observation import ObservationEncoder
from arpctl.models.prior import SkillPrior, expected_codes, smoothed_token_loss, token_loss
from arpctl.models.tokenizer import SkillTokenizer
from arpctl.util.distributed import mean_over_shards


STATE_STD_FLOOR = 1e-2  # in the state's own units (1 cm, 0.6 degrees, 1% of a [0, 1] gripper)


class Normalizer(nn.Module):
    def __init__(self, meta: DatasetMeta):
        super().__init__()
        low = torch.tensor(meta.action_low, dtype=torch.float32)
        high = torch.tensor(meta.action_high, dtype=torch.float32)
        # a constant action dimension would divide by zero: give it a unit range
        span = torch.where(high - low > 1e-6, high - low, torch.ones_like(high))
        self.register_buffer("action_center", (high + low) / 2)
        self.register_buffer("action_half_span", span / 2)
        self.register_buffer("state_mean", torch.tensor(meta.state_mean, dtype=torch.float32))
        # A state that barely moves over the whole dataset (reach's gripper: std ~1e-3) carries no
        # signal; dividing by its std would blow its sensor jitter up ~1000x. Floor at STATE_STD_FLOOR.
        std = torch.tensor(meta.state_std, dtype=torch.float32).clamp_min(STATE_STD_FLOOR)
        self.register_buffer("state_std", std)

    def actions(self, a: torch.Tensor) -> torch.Tensor:
        return (a - self.action_center) / self.action_half_span

    def unnormalize_actions(self, a: torch.Tensor) -> torch.Tensor:
        return a * self.action_half_span + self.action_center

    def states(self, s: torch.Tensor) -> torch.Tensor:
        return (s - self.state_mean) / self.state_std if s.shape[-1] else s


def to_tensors(batch: dict) -> dict:
    """numpy batch from ChunkDataset.batch() -> torch tensors (images stay uint8)."""
    out = {key: torch.from_numpy(np.ascontiguousarray(value)) for key, value in batch.items() if key != "images"}
    out["images"] = {cam: torch.from_numpy(np.ascontiguousarray(v)) for cam, v in batch["images"].items()}
    return out


def observation_encoder(cfg: RunConfig, meta: DatasetMeta) -> ObservationEncoder:
    return ObservationEncoder(meta.cameras, meta.image_shapes, meta.state_dim, cfg.train.history,
                              cfg.vision, cfg.prior.dim)


def masked_l1(pred: torch.Tensor, target: torch.Tensor, is_pad: torch.Tensor) -> torch.Tensor:
    weight = (~is_pad).unsqueeze(-1).to(pred.dtype)
    # a data-parallel shard divides by the mean count over ranks: the ranks' mean is the global mean
    count = mean_over_shards(weight.sum())
    return ((pred - target).abs() * weight).sum() / (count * pred.shape[-1]).clamp_min(1.0)


def executed_l1(pred: torch.Tensor, target: torch.Tensor, is_pad: torch.Tensor, steps: int) -> float:
    """L1 over the first `steps` actions of each chunk, the ones acted on before re-planning: it
    compares policies whose chunks differ in length."""
    return masked_l1(pred[:, :steps], target[:, :steps], is_pad[:, :steps]).item()


class SkillModel(nn.Module):
    """Stage I: the tokenizer, plus the observation encoder when alignment or obs-cond needs it."""

    def __init__(self, cfg: RunConfig, meta: DatasetMeta):
        super().__init__()
        self.cfg, self.meta = cfg, meta
        self.normalizer = Normalizer(meta)
        tok_cfg = copy.deepcopy(cfg.tokenizer)
        tok_cfg.action_dim = meta.action_dim
        self.obs_cond = tok_cfg.decoder == "obs-cond"
        self.aligned = cfg.align.weight > 0
        needs_obs = cfg.stage_one_trains_vision
        if needs_obs and not meta.cameras:
            raise ValueError("alignment and the obs-cond decoder need a dataset with camera images")
        tok_cfg.obs_dim = cfg.vision.visual_dim if self.obs_cond else 0
        self.tokenizer = SkillTokenizer(tok_cfg, obs_dim=tok_cfg.obs_dim)
        self.obs_encoder = observation_encoder(cfg, meta) if needs_obs else None
        self.alignment = None
        if self.aligned:
            with torch.no_grad():
                latent = self.tokenizer.encode(torch.zeros(1, tok_cfg.horizon, meta.action_dim))
            self.alignment = Alignment(latent[0].numel(), cfg.vision.visual_dim, cfg.align.proj_dim,
                                       cfg.align.temperature)

    def visual(self, batch: dict) -> torch.Tensor | None:
        if self.obs_encoder is None:
            return None
        return self.obs_encoder(batch["images"], self.normalizer.states(batch["states"])).visual

    def loss(self, batch: dict) -> tuple[torch.Tensor, dict]:
        actions = self.normalizer.actions(batch["actions"])
        visual = self.visual(batch)
        out = self.tokenizer(actions, obs_emb=visual if self.obs_cond else None)
        recon = masked_l1(out.recon.float(), actions, batch["action_is_pad"])
        loss = recon + out.quant.aux_loss
        logs = {"recon_l1": recon.item(), "quant_aux": float(out.quant.aux_loss.detach()),
                **{f"quant_{k}": v for k, v in out.quant.logs.items()}}
        if self.alignment is not None:
            align, align_logs = self.alignment(out.latent, visual)
            loss = loss + self.cfg.align.weight * align
            logs.update(align_logs)
        return loss, logs

    @torch.no_grad()
    def evaluate(self, batch: dict) -> dict:
        """Held-out metrics: reconstruction L1 against the mean-action baseline, codebook use, retrieval."""
        actions = self.normalizer.actions(batch["actions"])
        visual = self.visual(batch)
        out = self.tokenizer(actions, obs_emb=visual if self.obs_cond else None)
        valid = ~batch["action_is_pad"]
        mean_action = actions[valid].mean(0)
        logs = {"recon_l1": masked_l1(out.recon.float(), actions, batch["action_is_pad"]).item(),
                "mean_action_l1": masked_l1(mean_action.expand_as(actions), actions, batch["action_is_pad"]).item(),
                **{f"quant_{k}": v for k, v in out.quant.logs.items()}}
        if self.alignment is not None:
            logs.update(self.alignment(out.latent, visual)[1])
        return logs


class ARPPolicy(nn.Module):
    """Stage II: context encoder + skill prior + refinement head over a frozen Stage I tokenizer."""

    def __init__(self, cfg: RunConfig, meta: DatasetMeta, skill: SkillModel):
        super().__init__()
        self.cfg, self.meta = cfg, meta
        self.normalizer = copy.deepcopy(skill.normalizer)
        self.tokenizer = copy.deepcopy(skill.tokenizer).requires_grad_(False)
        self.obs_cond = skill.obs_cond
        # the obs-cond decoder keeps the Stage I encoder it was trained with, frozen
        self.decoder_obs_encoder = (copy.deepcopy(skill.obs_encoder).requires_grad_(False)
                                    if self.obs_cond else None)
        self.obs_encoder = observation_encoder(cfg, meta)
        if skill.obs_encoder is not None:
            # the (aligned) Stage I vision encoder is the one Stage II starts from
            self.obs_encoder.load_state_dict(skill.obs_encoder.state_dict())
        if cfg.train.freeze_vision:
            self.obs_encoder.requires_grad_(False)
        dim = cfg.prior.dim
        self.task_embedding = nn.Embedding(max(len(meta.tasks), 1), dim)
        with torch.no_grad():
            n_ctx = 1 + self._obs_tokens(self._dummy_batch(1)).shape[1]
        self.prior = SkillPrior(self.tokenizer.codebook_size, self.tokenizer.num_tokens, dim,
                                cfg.prior.layers, cfg.prior.heads, n_ctx, dropout=cfg.prior.dropout)
        self.head = build_head(cfg.head.name, dim, cfg.tokenizer.horizon, meta.action_dim, cfg.head)
        # the head's loss is a mean over the chunk's H x d elements, the prior's over its N tokens
        self.refine_scale = (cfg.tokenizer.horizon * meta.action_dim / self.tokenizer.num_tokens
                             if cfg.head.reduction == "chunk" else 1.0)

    @property
    def samples_actions(self) -> bool:
        """True when acting draws random numbers: top-k token sampling, or a head that samples noise."""
        return bool(self.cfg.prior.top_k) or self.head.samples

    def _dummy_batch(self, b: int) -> dict:
        h = self.cfg.train.history
        shapes = self.meta.image_shapes
        return {"images": {c: torch.zeros(b, h, *shapes[c], 3, dtype=torch.uint8) for c in self.meta.cameras},
                "states": torch.zeros(b, h, self.meta.state_dim),
                "task_index": torch.zeros(b, dtype=torch.long)}

    def _obs_tokens(self, batch: dict) -> torch.Tensor:
        return self.obs_encoder(batch["images"], self.normalizer.states(batch["states"])).tokens

    def context(self, batch: dict) -> torch.Tensor:
        task = self.task_embedding(batch["task_index"]).unsqueeze(1)
        return torch.cat([task, self._obs_tokens(batch).to(task.dtype)], dim=1)

    def _decode(self, tokens: torch.Tensor, logits: torch.Tensor | None, batch: dict) -> torch.Tensor:
        """The chunk of tokens (B,N), or with prior.decode `expected` and logits (B,N,V) given, of
        each token's expected code under the prior's distribution."""
        obs_emb = None
        if self.decoder_obs_encoder is not None:
            obs_emb = self.decoder_obs_encoder(batch["images"], self.normalizer.states(batch["states"])).visual
        if self.cfg.prior.decode == "expected" and logits is not None:
            codes = expected_codes(logits, self.tokenizer.quantizer.code_table())
            return self.tokenizer.decoder(codes, obs_emb).float()
        return self.tokenizer.decode_indices(tokens, obs_emb=obs_emb).float()

    def train(self, mode: bool = True) -> "ARPPolicy":
        super().train(mode)
        # frozen parts stay in eval mode (no dropout, no VQ codebook updates, no augmentation)
        self.tokenizer.eval()
        if self.decoder_obs_encoder is not None:
            self.decoder_obs_encoder.eval()
        return self

    def loss(self, batch: dict, refine_weight: float) -> tuple[torch.Tensor, dict]:
        actions = self.normalizer.actions(batch["actions"])
        with torch.no_grad():
            target_tokens = self.tokenizer.tokenize(actions)
        context = self.context(batch)
        logits, cond = self.prior(context, target_tokens)
        logits = logits.float()
        ce, token_logs = token_loss(logits, target_tokens)
        width = self.cfg.prior.code_smoothing
        prior_loss = ce if width <= 0 else smoothed_token_loss(
            logits, target_tokens, self.tokenizer.quantizer.neighbour_grid(), width)
        with torch.no_grad():
            # a_base is decoded from the prior's own predictions: teacher-forced argmax, or the
            # greedy generation inference refines (cfg.head.base)
            predicted = logits.argmax(-1)
            tokens, base_logits = self._base_tokens(context, predicted, logits)
            # made-up mistakes (token noise) are decoded as tokens: the prior's distribution did not make them
            noiseless = self.cfg.head.token_noise <= 0
            base = self._decode(self._noisy(tokens), base_logits if noiseless else None, batch)
        residual = actions - base
        refine, head_logs = self.head.loss(cond.float(), base, residual)
        loss = prior_loss + refine_weight * self.refine_scale * refine
        # prior_loss is the term optimised (smoothed targets), prior_ce the one-hot cross-entropy
        logs = {"prior_loss": prior_loss.item(), "prior_ce": ce.item(), "token_acc": token_logs["token_acc"],
                "refine_loss": float(refine.detach()), "base_l1": masked_l1(base, actions, batch["action_is_pad"]).item(),
                **{f"head_{k}": v for k, v in head_logs.items()}}
        return loss, logs

    def _base_tokens(self, context: torch.Tensor, teacher_forced: torch.Tensor, teacher_logits: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """The tokens (B,N) the head's base is decoded from, and the logits (B,N,V) they came from."""
        # a head that makes no network pass (none) learns nothing from the base: skip the generation
        mode = self.cfg.head.base if self.head.passes_per_sample else "teacher"
        if mode == "teacher":
            return teacher_forced, teacher_logits
        was_training = self.prior.training
        self.prior.eval()  # generation as at inference: no dropout
        generated, _, logits = self.prior.generate_with_logits(context.detach(), temperature=0.0)
        self.prior.train(was_training)
        if mode == "generated":
            return generated, logits
        pick = torch.rand(generated.shape[0], 1, device=generated.device) < 0.5
        return torch.where(pick, generated, teacher_forced), torch.where(pick[..., None], logits, teacher_logits)

    def _noisy(self, tokens: torch.Tensor) -> torch.Tensor:
        """cfg.head.token_noise of the tokens replaced by a neighbouring code (training only)."""
        rate = self.cfg.head.token_noise
        if rate <= 0:
            return tokens
        hit = torch.rand(tokens.shape, device=tokens.device) < rate
        return torch.where(hit, self.tokenizer.quantizer.near_miss(tokens), tokens)

    @torch.inference_mode()
    def predict(self, batch: dict, generator: torch.Generator | None = None, greedy: bool = False) -> dict:
        """Sample token chunks, decode and refine; normalised units, for evaluation and acting."""
        cfg = self.cfg.prior
        context = self.context(batch)
        temperature = cfg.temperature if cfg.top_k and not greedy else 0.0
        tokens, cond, logits = self.prior.generate_with_logits(context, temperature=temperature,
                                                               top_k=cfg.top_k or None, generator=generator)
        base = self._decode(tokens, logits, batch)
        refined = base + self.head.sample(cond.float(), base, generator=generator)
        return {"tokens": tokens, "base": base, "refined": refined}

    @torch.inference_mode()
    def act(self, batch: dict, generator: torch.Generator | None = None) -> np.ndarray:
        """(B, H, action_dim) action chunks in the dataset's units."""
        refined = self.predict(batch, generator)["refined"]
        return self.normalizer.unnormalize_actions(refined).cpu().numpy()

    @torch.no_grad()
    def evaluate(self, batch: dict) -> dict:
        """Offline metrics on held-out data: token accuracy, action error before/after refinement."""
        actions = self.normalizer.actions(batch["actions"])
        target = self.tokenizer.tokenize(actions)
        pred = self.predict(batch, greedy=True)
        is_pad = batch["action_is_pad"]
        return {"token_acc": (pred["tokens"] == target).float().mean().item(),
                "base_l1": masked_l1(pred["base"], actions, is_pad).item(),
                "refined_l1": masked_l1(pred["refined"], actions, is_pad).item(),
                "executed_l1": executed_l1(pred["refined"], actions, is_pad, self.cfg.train.execute_steps)}
