import math

import pytest
import torch

from arpctl.config import TokenizerConfig
from arpctl.util.errors import UsageError
from arpctl.models.tokenizer import SkillTokenizer
from arpctl.quantizers import QUANTIZERS

OBS_DIM = 6


def tiny_cfg(**overrides) -> TokenizerConfig:
    base = dict(action_dim=2, horizon=16, downsample=4, width=32, heads=2, encoder_layers=1, decoder_layers=1,
                vq_codebook_size=64, vq_dim=8, lfq_bits=8)
    base.update(overrides)
    return TokenizerConfig(**base)


def smooth_curves(n: int, generator: torch.Generator, horizon: int = 16, dims: int = 2) -> torch.Tensor:
    """Sinusoid segments with a random amplitude and phase per dim."""
    t = torch.linspace(0, 1, horizon)[None, :, None]
    amp = torch.rand(n, 1, dims, generator=generator) * 0.8 + 0.2
    phase = torch.rand(n, 1, dims, generator=generator) * 2 * math.pi
    return amp * torch.sin(2 * math.pi * 0.75 * t + phase)


@pytest.mark.parametrize("decoder", ["state-independent", "obs-cond"])
@pytest.mark.parametrize("quantizer", sorted(QUANTIZERS))
def test_shapes_for_every_quantizer_and_decoder(quantizer, decoder):
    torch.manual_seed(0)
    tok = SkillTokenizer(tiny_cfg(quantizer=quantizer, decoder=decoder), obs_dim=OBS_DIM)
    actions = torch.randn(3, 16, 2)
    obs = torch.randn(3, OBS_DIM)
    out = tok(actions, obs)
    assert tok.num_tokens == 4
    assert out.recon.shape == (3, 16, 2)
    assert out.latent.shape == (3, 4, tok.quantizer.dim)
    assert out.quant.indices.shape == (3, 4)
    tok.eval()
    indices = tok.tokenize(actions)
    assert int(indices.max()) < tok.codebook_size
    torch.testing.assert_close(tok.decode_indices(indices, obs), tok(actions, obs).recon)


def test_encoder_is_causal_at_block_granularity():
    torch.manual_seed(0)
    tok = SkillTokenizer(tiny_cfg(conv_kernels=(5, 3, 3), conv_strides=(2, 2, 1))).eval()
    actions = torch.randn(2, 16, 2)
    latent = tok.encode(actions)
    for t in range(16):
        changed = actions.clone()
        changed[:, t] += 1.0
        diff = (tok.encode(changed) - latent).abs().amax(dim=(0, 2))
        block = t // 4          # token i covers actions 4i .. 4i+3
        assert torch.all(diff[:block] == 0), f"action {t} changed an earlier token"
        assert diff[block] > 0, f"action {t} did not reach its own token"


def test_short_fit_beats_the_mean():
    torch.manual_seed(0)
    tok = SkillTokenizer(tiny_cfg(quantizer="fsq"))
    opt = torch.optim.AdamW(tok.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(1)
    val = smooth_curves(256, gen)
    mean_l1 = (val - val.mean(dim=0)).abs().mean()
    for _ in range(200):
        actions = smooth_curves(64, gen)
        out = tok(actions)
        loss = (out.recon - actions).abs().mean() + out.quant.aux_loss
        opt.zero_grad()
        loss.backward()
        opt.step()
    tok.eval()
    with torch.no_grad():
        l1 = (tok(val).recon - val).abs().mean()
    assert l1 < 0.5 * mean_l1


def test_obs_cond_decoder_uses_obs_and_state_independent_ignores_it():
    torch.manual_seed(0)
    actions = torch.randn(4, 16, 2)
    obs_a, obs_b = torch.randn(4, OBS_DIM), torch.randn(4, OBS_DIM)
    cond = SkillTokenizer(tiny_cfg(decoder="obs-cond"), obs_dim=OBS_DIM).eval()
    assert not torch.allclose(cond(actions, obs_a).recon, cond(actions, obs_b).recon)
    free = SkillTokenizer(tiny_cfg()).eval()
    torch.testing.assert_close(free(actions, obs_a).recon, free(actions, obs_b).recon)
    torch.testing.assert_close(free(actions, obs_a).recon, free(actions).recon)
    with pytest.raises(UsageError, match="obs_emb"):
        cond(actions)
    with pytest.raises(UsageError, match="obs_emb"):
        cond(actions, torch.randn(4, OBS_DIM + 1))
    with pytest.raises(UsageError, match="obs_dim"):
        SkillTokenizer(tiny_cfg(decoder="obs-cond"))


def test_same_seed_same_model_and_training():
    def run() -> tuple[torch.Tensor, torch.Tensor]:
        torch.manual_seed(7)
        tok = SkillTokenizer(tiny_cfg(quantizer="vq"))
        opt = torch.optim.AdamW(tok.parameters(), lr=1e-3)
        for _ in range(3):
            actions = torch.randn(8, 16, 2)
            out = tok(actions)
            loss = (out.recon - actions).abs().mean() + out.quant.aux_loss
            opt.zero_grad()
            loss.backward()
            opt.step()
        return out.recon.detach(), tok.quantizer.codebook.clone()
    (recon_a, book_a), (recon_b, book_b) = run(), run()
    assert torch.equal(recon_a, recon_b) and torch.equal(book_a, book_b)


def test_tokenize_never_moves_a_vq_codebook():
    torch.manual_seed(0)
    tok = SkillTokenizer(tiny_cfg(quantizer="vq"))
    tok(torch.randn(8, 16, 2))                 # a training step initialises the codebook
    before = tok.quantizer.codebook.clone()
    tok.tokenize(torch.randn(8, 16, 2) + 5)     # still in train mode
    assert torch.equal(before, tok.quantizer.codebook)


def test_bad_shapes_and_configs_are_clear_errors():
    tok = SkillTokenizer(tiny_cfg())
    with pytest.raises(UsageError, match=r"actions: expected shape \(B, 16, 2\)"):
        tok.encode(torch.randn(2, 15, 2))
    with pytest.raises(UsageError, match=r"indices"):
        tok.decode_indices(torch.full((2, 4), tok.codebook_size))
    with pytest.raises(UsageError, match="smaller than its stride"):
        SkillTokenizer(tiny_cfg(conv_kernels=(1, 3, 3)))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_mish_matches_torchs_when_its_gradient_arrives_transposed(dtype):
    from arpctl.models.layers import Mish

    # the tokenizer's conv block: Mish on (B, T, C), its output transposed back to (B, C, T)
    x = (torch.randn(6, 8, 16) * 3).to(dtype)
    upstream = torch.randn(6, 16, 8).to(dtype)
    grads = []
    for act in (Mish(), torch.nn.Mish()):
        leaf = x.clone().requires_grad_()
        out = act(leaf)
        (out.transpose(1, 2) * upstream).sum().backward()
        grads.append((out.detach(), leaf.grad))
    assert torch.equal(grads[0][0], grads[1][0])
    tolerance = {"rtol": 1e-5, "atol": 1e-6} if dtype == torch.float32 else {"rtol": 2e-2, "atol": 2e-2}
    torch.testing.assert_close(grads[0][1], grads[1][1], **tolerance)
    assert grads[0][1].abs().sum() > 0
    assert torch.autograd.gradcheck(Mish(), (torch.randn(3, 4, 5, dtype=torch.double, requires_grad=True),))
