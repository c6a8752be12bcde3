import pytest
import torch

from arpctl.config import VisionConfig
from arpctl.util.errors import UsageError
from arpctl.models.alignment import Alignment
from arpctl.models.vision import VisionEncoder


def dot_images(n: int, gen: torch.Generator, size: int = 32) -> tuple[torch.Tensor, torch.Tensor]:
    """uint8 (n, size, size, 3) images of one blurred dot, and its position in [0, 1]^2."""
    pos = torch.rand(n, 2, generator=gen) * (size - 6) + 3
    yy, xx = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    d2 = (yy[None] - pos[:, 1, None, None]) ** 2 + (xx[None] - pos[:, 0, None, None]) ** 2
    img = (255 * torch.exp(-d2 / 4.0)).to(torch.uint8)[..., None].expand(-1, -1, -1, 3).contiguous()
    return img, pos / size


def test_loss_logs_and_symmetry():
    torch.manual_seed(0)
    align = Alignment(latent_dim=12, visual_dim=5, proj_dim=8, temperature=0.1)
    latent, visual = torch.randn(6, 4, 3), torch.randn(6, 5)
    loss, logs = align(latent, visual)
    logits = align.similarities(latent, visual)
    assert logits.shape == (6, 6) and logits.abs().max() <= 1 / 0.1 + 1e-4    # cosine / tau
    labels = torch.arange(6)
    expected = 0.5 * (torch.nn.functional.cross_entropy(logits, labels)
                      + torch.nn.functional.cross_entropy(logits.t(), labels))
    torch.testing.assert_close(loss, expected)
    assert set(logs) == {"align_loss", "retrieval_top1"}
    assert logs["retrieval_top1"] == (logits.argmax(1) == labels).float().mean().item()


def test_gradient_never_reaches_the_latent():
    torch.manual_seed(0)
    align = Alignment(latent_dim=12, visual_dim=5)
    latent = torch.randn(6, 4, 3, requires_grad=True)
    visual = torch.randn(6, 5, requires_grad=True)
    loss, _ = align(latent, visual)
    loss.backward()
    assert latent.grad is None
    assert visual.grad is not None and visual.grad.abs().sum() > 0
    assert all(p.grad is not None for p in align.g_q.parameters())


def test_training_vision_and_projectors_retrieves_the_paired_latent():
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    mix = torch.randn(2, 12, generator=gen)
    to_latent = lambda pos: torch.tanh(3 * pos @ mix).view(-1, 4, 3)    # the "skill" the image precedes
    vision = VisionEncoder(VisionConfig(channels=(8, 16), visual_dim=32, shift_pixels=0, color_jitter=0.0), (32, 32))
    align = Alignment(latent_dim=12, visual_dim=32, proj_dim=16, temperature=0.1, hidden=64)
    opt = torch.optim.AdamW([*vision.parameters(), *align.parameters()], lr=3e-3)
    val_images, val_pos = dot_images(32, gen)
    with torch.no_grad():
        _, before = align(to_latent(val_pos), vision(val_images))
    for _ in range(150):
        images, pos = dot_images(32, gen)
        loss, _ = align(to_latent(pos), vision(images))
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        _, after = align(to_latent(val_pos), vision(val_images))
    chance = 1 / 32
    assert before["retrieval_top1"] < 4 * chance
    assert after["retrieval_top1"] > 10 * chance
    assert after["align_loss"] < before["align_loss"] - 1.0


def test_bfloat16_autocast_keeps_float32_logits():
    align = Alignment(latent_dim=12, visual_dim=5)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        logits = align.similarities(torch.randn(4, 4, 3), torch.randn(4, 5))
    assert logits.dtype == torch.float32


def test_wrong_sizes_are_clear_errors():
    align = Alignment(latent_dim=12, visual_dim=5)
    with pytest.raises(UsageError, match="alignment: expected latent"):
        align(torch.randn(4, 4, 4), torch.randn(4, 5))
    with pytest.raises(UsageError, match="no camera"):
        Alignment(latent_dim=12, visual_dim=0)
