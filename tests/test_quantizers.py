import math

import pytest
import torch

from arpctl.config import TokenizerConfig
from arpctl.util.errors import UsageError
from arpctl.quantizers import FSQ, QUANTIZERS, VQ, build_quantizer, codebook_usage

SMALL = dict(fsq_levels=(8, 5, 5, 5), vq_codebook_size=64, vq_dim=8, lfq_bits=6)


def make(name: str):
    torch.manual_seed(0)
    return build_quantizer(TokenizerConfig(quantizer=name, **SMALL))


@pytest.mark.parametrize("name", sorted(QUANTIZERS))
def test_contract_shapes_ranges_and_decode(name):
    q = make(name)
    latent = torch.randn(16, 8, q.dim) * 2
    out = q(latent)
    assert out.codes.shape == latent.shape and out.codes.dtype == torch.float32
    assert out.indices.shape == (16, 8) and out.indices.dtype == torch.int64
    assert int(out.indices.min()) >= 0 and int(out.indices.max()) < q.codebook_size
    assert out.aux_loss.ndim == 0 and torch.isfinite(out.aux_loss)
    assert 0 < out.logs["usage"] <= 1 and 1 <= out.logs["perplexity"] <= q.codebook_size
    torch.testing.assert_close(q.decode_indices(out.indices), out.codes.detach())


@pytest.mark.parametrize("name", sorted(QUANTIZERS))
def test_gradients_reach_the_latent(name):
    q = make(name)
    latent = (torch.randn(4, 8, q.dim) * 0.5).requires_grad_()
    out = q(latent)
    (out.codes * torch.randn_like(out.codes)).sum().backward()
    assert latent.grad is not None and torch.isfinite(latent.grad).all()
    assert (latent.grad.abs() > 0).float().mean() > 0.9


@pytest.mark.parametrize("name", sorted(QUANTIZERS))
def test_bfloat16_autocast_gives_float32_codes(name):
    q = make(name)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = q(torch.randn(2, 8, q.dim).bfloat16())
    assert out.codes.dtype == torch.float32


def test_fsq_codebook_size_levels_and_range():
    q = FSQ((8, 5, 5, 5))
    assert q.codebook_size == math.prod((8, 5, 5, 5)) == 1000 and q.dim == 4
    out = q(torch.randn(64, 32, 4) * 10)
    assert out.codes.min() >= -1 and out.codes.max() <= 1
    # each dim takes exactly L distinct values on saturating inputs
    for d, level in enumerate((8, 5, 5, 5)):
        assert out.codes[..., d].unique().numel() == level
    assert out.aux_loss.item() == 0.0


def test_fsq_index_is_mixed_radix():
    q = FSQ((3, 4))
    # level digits (d0, d1) -> index d0 + 3 * d1
    codes = q.decode_indices(torch.tensor([[0, 1, 3, 11]]))
    digits = (codes * q.half_width + q.half_width).round().long()
    assert digits[0].tolist() == [[0, 0], [1, 0], [0, 1], [2, 3]]


def test_vq_initialises_from_data_and_moves_under_ema():
    torch.manual_seed(0)
    q = VQ(codebook_size=16, dim=4, decay=0.8)
    centres = torch.randn(16, 4) * 5
    data = centres[torch.randint(16, (512,))] + 0.01 * torch.randn(512, 4)
    q(data.view(64, 8, 4))
    assert bool(q.initialised)
    # k-means++ seeds land on data points
    assert torch.cdist(q.codebook, data).min(dim=1).values.max() < 0.1
    before = q.codebook.clone()
    q(data.view(64, 8, 4) + 1.0)
    assert not torch.allclose(before, q.codebook)
    # the codebook moves towards the shifted latents, by (1 - decay) of the way on a first step
    moved = (q.codebook - before).mean(dim=0)
    assert torch.all(moved > 0.1)


def test_vq_no_update_in_eval_or_without_grad():
    q = make("vq")
    q(torch.randn(8, 8, q.dim))          # initialise
    before = q.codebook.clone()
    with torch.no_grad():
        q(torch.randn(8, 8, q.dim) + 3)
    q.eval()
    q(torch.randn(8, 8, q.dim) + 3)
    assert torch.equal(before, q.codebook)


def test_vq_commitment_loss_and_dead_code_restart():
    torch.manual_seed(0)
    q = VQ(codebook_size=8, dim=2, commitment=1.0, dead_code_steps=3)
    latent = torch.randn(4, 8, 2)
    out = q(latent)
    expected = ((latent - out.codes.detach()) ** 2).mean()
    torch.testing.assert_close(out.aux_loss, expected)
    q.codebook[0] = 1e3                 # a code far from every latent is never chosen
    for _ in range(3):
        q(torch.randn(4, 8, 2))
    assert q.codebook[0].abs().max() < 10   # restarted at a batch latent


def test_lfq_codes_indices_and_entropy_penalty():
    q = make("lfq")
    latent = torch.tensor([[[0.3, -0.2, 0.1, -0.5, 0.9, 0.4]]])
    out = q(latent)
    assert out.codes.tolist() == [[[1.0, -1.0, 1.0, -1.0, 1.0, 1.0]]]
    assert out.indices.item() == 0b101011 and q.codebook_size == 64
    # collapsed codes (every latent the same) are penalised more than spread-out ones
    collapsed = q(torch.ones(1, 64, 6)).aux_loss
    spread = q(q.decode_indices(torch.arange(64)[None])).aux_loss
    assert collapsed > spread


def test_usage_helper():
    logs = codebook_usage(torch.tensor([[0, 0, 1, 1]]), 4)
    assert logs["usage"] == 0.5 and abs(logs["perplexity"] - 2.0) < 1e-5


def test_wrong_latent_dim_is_a_clear_error():
    q = make("fsq")
    with pytest.raises(UsageError, match=r"\(B, N, 4\)"):
        q(torch.randn(2, 8, 5))
    with pytest.raises(UsageError, match="quantizer"):
        build_quantizer(TokenizerConfig(quantizer="rvq"))


@pytest.mark.parametrize("name", sorted(QUANTIZERS))
def test_a_near_miss_is_another_valid_code_close_to_the_original(name):
    q = make(name)
    indices = torch.arange(q.codebook_size).repeat(4)     # every code, its edges included
    near = q.near_miss(indices)
    assert near.shape == indices.shape and near.dtype == torch.int64
    assert int(near.min()) >= 0 and int(near.max()) < q.codebook_size
    assert bool((near != indices).all())
    codes, moved = q.decode_indices(indices), q.decode_indices(near)
    if name == "fsq":     # one dimension, one level
        steps = (moved - codes) * q.half_width
        assert bool(((steps.abs() > 1e-6).sum(-1) == 1).all()) and steps.abs().max() == pytest.approx(1.0)
    elif name == "lfq":   # one bit
        assert bool(((moved != codes).sum(-1) == 1).all())
    else:                 # among the nearest codes: closer than a random other code, on average
        others = q.decode_indices(torch.randint(0, q.codebook_size, indices.shape))
        assert (moved - codes).norm(dim=-1).mean() < (others - codes).norm(dim=-1).mean()


def test_fsq_near_misses_reach_both_neighbours():
    q = FSQ((8, 5, 5, 5))
    torch.manual_seed(0)
    middle = torch.full((2000,), 2 + 2 * 8 + 2 * 40 + 2 * 200)   # digits (2, 2, 2, 2)
    assert set((q.near_miss(middle) - middle).tolist()) == {-200, -40, -8, -1, 1, 8, 40, 200}


def test_vq_near_misses_follow_a_changed_codebook():
    q = make("vq")
    first = q.near_miss(torch.zeros(50, dtype=torch.long))
    q.codebook.mul_(-1).add_(torch.randn_like(q.codebook))     # a different codebook, same object
    expected = set(squared_distances_rank(q.codebook, 0)[:4])
    assert set(q.near_miss(torch.zeros(200, dtype=torch.long)).tolist()) <= expected
    assert first.shape == (50,)


def squared_distances_rank(codebook: torch.Tensor, code: int) -> list[int]:
    d = ((codebook - codebook[code]) ** 2).sum(-1)
    d[code] = float("inf")
    return d.argsort().tolist()
