import pytest
import torch

from arpctl.models.prior import SkillPrior, sample_logits

V, N, DIM, LC = 17, 6, 32, 3


def tiny_prior(seed: int = 0, dropout: float = 0.0) -> SkillPrior:
    torch.manual_seed(seed)
    return SkillPrior(vocab_size=V, num_tokens=N, dim=DIM, layers=2, heads=4, context_len=LC,
                      dropout=dropout).eval()


def test_forward_shapes_and_cond_sees_only_the_context():
    prior = tiny_prior()
    context = torch.randn(4, LC, DIM)
    a = torch.randint(0, V, (4, N))
    b = a.clone()
    b[:, 2:] = (b[:, 2:] + 1) % V
    logits_a, cond_a = prior(context, a)
    logits_b, cond_b = prior(context, b)
    assert logits_a.shape == (4, N, V) and cond_a.shape == (4, DIM)
    # causal: cond and the logits for z_1..z_3 depend on z_1, z_2 only, later ones change
    torch.testing.assert_close(cond_a, cond_b)
    torch.testing.assert_close(logits_a[:, :3], logits_b[:, :3])
    assert not torch.allclose(logits_a[:, 3:], logits_b[:, 3:])
    # ... and the context does change them
    _, cond_c = prior(torch.randn(4, LC, DIM), a)
    assert not torch.allclose(cond_a, cond_c)


def test_shorter_context_is_accepted_and_longer_rejected():
    prior = tiny_prior()
    logits, _ = prior(torch.randn(2, LC - 1, DIM), torch.randint(0, V, (2, N)))
    assert logits.shape == (2, N, V)
    with pytest.raises(ValueError, match="context_len"):
        prior(torch.randn(2, LC + 1, DIM), torch.randint(0, V, (2, N)))
    with pytest.raises(ValueError, match="tokens"):
        prior(torch.randn(2, LC, DIM), torch.randint(0, V, (2, N + 1)))


def test_greedy_generate_cached_equals_uncached_and_matches_teacher_forcing():
    prior = tiny_prior()
    context = torch.randn(5, LC, DIM)
    cached, cond_cached = prior.generate(context, temperature=0)
    uncached, cond_uncached = prior.generate(context, temperature=0, use_cache=False)
    assert cached.shape == (5, N) and cached.dtype == torch.long
    assert torch.equal(cached, uncached)
    torch.testing.assert_close(cond_cached, cond_uncached)
    # feeding the greedy tokens back teacher-forced reproduces them as the argmax at every position
    logits, cond = prior(context, cached)
    assert torch.equal(logits.argmax(-1), cached)
    torch.testing.assert_close(cond, cond_cached, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("top_k", [None, 4])
def test_sampled_generate_cached_equals_uncached_with_the_same_seed(top_k):
    prior = tiny_prior()
    context = torch.randn(8, LC, DIM)
    cached, _ = prior.generate(context, temperature=1.5, top_k=top_k,
                               generator=torch.Generator().manual_seed(7))
    uncached, _ = prior.generate(context, temperature=1.5, top_k=top_k,
                                 generator=torch.Generator().manual_seed(7), use_cache=False)
    assert torch.equal(cached, uncached)
    assert cached.shape == (8, N)
    assert int(cached.min()) >= 0 and int(cached.max()) < V
    other, _ = prior.generate(context, temperature=1.5, top_k=top_k,
                              generator=torch.Generator().manual_seed(8))
    assert not torch.equal(cached, other)  # the generator really drives the sampling


def test_top_k_restricts_tokens_to_the_k_most_likely():
    prior = tiny_prior()
    context = torch.randn(64, LC, DIM)
    tokens, cond = prior.generate(context, temperature=1.0, top_k=2, generator=torch.Generator().manual_seed(0))
    first_logits = prior.out(cond)
    allowed = torch.topk(first_logits, 2, dim=-1).indices
    assert bool((allowed == tokens[:, :1]).any(dim=1).all())
    assert len(torch.unique(tokens[:, 0])) >= 2  # it samples, not just argmax


def test_teacher_forced_cross_entropy_falls_on_a_fixed_batch():
    prior = tiny_prior(dropout=0.1).train()
    gen = torch.Generator().manual_seed(0)
    context = torch.randn(16, LC, DIM, generator=gen)
    tokens = torch.randint(0, V, (16, N), generator=gen)
    opt = torch.optim.Adam(prior.parameters(), lr=3e-3)
    first, logs = prior.loss(context, tokens)
    assert 0.0 <= logs["token_acc"] <= 1.0
    for _ in range(60):
        ce, logs = prior.loss(context, tokens)
        opt.zero_grad()
        ce.backward()
        opt.step()
    prior.eval()
    last, logs = prior.loss(context, tokens)
    assert last.item() < 0.3 * first.item()
    assert logs["token_acc"] > 0.9


@pytest.mark.parametrize("top_k", [None, 3])
def test_sampling_frequencies_follow_the_tempered_distribution(top_k):
    logits = torch.tensor([0.0, 2.0, -1.0, 1.0, -30.0])  # unsorted: top-3 are 1, 3, 0
    rows = 40000
    draws = sample_logits(logits.expand(rows, -1), temperature=2.0, top_k=top_k,
                          generator=torch.Generator().manual_seed(0))
    kept = logits if top_k is None else logits.masked_fill(torch.tensor([False, False, True, False, True]), float("-inf"))
    expected = torch.softmax(kept / 2.0, dim=0)
    freq = torch.bincount(draws, minlength=5).float() / rows
    torch.testing.assert_close(freq, expected, atol=0.01, rtol=0)
    assert torch.equal(sample_logits(logits[None], temperature=0, top_k=top_k, generator=None), torch.tensor([1]))


def test_generate_with_logits_returns_the_logits_each_greedy_token_is_the_argmax_of():
    prior = tiny_prior()
    context = torch.randn(4, LC, DIM)
    tokens, cond, logits = prior.generate_with_logits(context, temperature=0)
    assert logits.shape == (4, N, V)
    assert torch.equal(logits.argmax(-1), tokens)
    # the teacher-forced pass over those tokens gives the same logits
    forced, forced_cond = prior(context, tokens)
    torch.testing.assert_close(forced.float(), logits, atol=1e-5, rtol=1e-4)
    plain, plain_cond = prior.generate(context, temperature=0)
    assert torch.equal(plain, tokens) and torch.equal(plain_cond, cond)


def test_smoothed_code_targets_weigh_codes_by_their_distance_on_the_neighbour_grid():
    from arpctl.models.prior import smoothed_code_targets
    from arpctl.quantizers.fsq import FSQ

    fsq = FSQ((5, 3))
    grid = fsq.neighbour_grid()
    target = torch.tensor([[7]])                 # digits (2, 1): the centre of both dimensions
    q = smoothed_code_targets(grid, target, width=0.5)[0, 0]
    torch.testing.assert_close(q.sum(), torch.tensor(1.0))
    digits = (torch.arange(15)[:, None] // fsq.basis) % fsq.levels.long()
    steps = (digits - digits[7]).abs().sum(-1)
    # one level off in one dimension: exp(-1 / (2 * 0.25)) of the target's weight; two off: exp(-4)
    ratio = q[steps == 1] / q[7]
    torch.testing.assert_close(ratio, torch.full_like(ratio, float(torch.exp(torch.tensor(-2.0)))))
    assert q.argmax() == 7 and (q[steps == 2] < q[steps == 1].min()).all()
    # a narrow width is the one-hot target
    assert smoothed_code_targets(grid, target, width=1e-3)[0, 0, 7] > 1 - 1e-6


def test_expected_codes_are_the_code_under_a_confident_distribution_and_between_codes_otherwise():
    from arpctl.models.prior import expected_codes
    from arpctl.quantizers.fsq import FSQ

    fsq = FSQ((5, 3))
    table = fsq.code_table()
    confident = torch.full((1, 1, 15), -1e4)
    confident[0, 0, 4] = 0.0
    torch.testing.assert_close(expected_codes(confident, table)[0, 0], table[4])
    split = torch.full((1, 1, 15), -1e4)
    split[0, 0, [3, 4]] = 0.0
    torch.testing.assert_close(expected_codes(split, table)[0, 0], (table[3] + table[4]) / 2)


@pytest.mark.parametrize("name", ["fsq", "lfq", "vq"])
def test_every_quantizers_neighbour_grid_puts_a_near_miss_about_one_step_away(name):
    from arpctl.config import TokenizerConfig
    from arpctl.quantizers import build_quantizer

    torch.manual_seed(0)
    cfg = TokenizerConfig(quantizer=name)
    quantizer = build_quantizer(cfg)
    grid = quantizer.neighbour_grid()
    assert grid.shape == (quantizer.codebook_size, quantizer.dim)
    codes = torch.randint(0, quantizer.codebook_size, (1, 200))
    distance = (grid[quantizer.near_miss(codes)] - grid[codes]).norm(dim=-1)
    limit = 1.0 + 1e-5 if name != "vq" else 3.0   # VQ: one nearest-neighbour distance is 1 on average
    assert (distance > 0).all() and (distance <= limit).all()
