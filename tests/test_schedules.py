import math

import pytest

from arpctl.util.errors import UsageError
from arpctl.train.schedules import cosine_lr, refine_weight


@pytest.mark.parametrize("epoch, k, t0, expected", [
    (5, 1.0, 5.0, 0.5),                       # at t0: exactly one half
    (6, 1.0, 5.0, 0.7310585786300049),        # 1 / (1 + e^-1)
    (3, 1.0, 5.0, 0.11920292202211755),       # 1 / (1 + e^2)
    (0, 2.0, 5.0, 4.5397868702434395e-05),    # 1 / (1 + e^10)
    (10, 0.5, 4.0, 0.9525741268224334),       # 1 / (1 + e^-3)
])
def test_refine_weight_matches_hand_computed_values(epoch, k, t0, expected):
    assert refine_weight(epoch, k, t0) == pytest.approx(expected, rel=1e-12)


def test_refine_weight_is_stable_far_from_t0():
    assert refine_weight(-1e6, 1.0, 5.0) == 0.0
    assert refine_weight(1e6, 1.0, 5.0) == 1.0


def test_cosine_lr_endpoints_midpoint_and_warmup():
    assert cosine_lr(0, 100, 1e-3, 1e-4) == pytest.approx(1e-3)
    assert cosine_lr(50, 100, 1e-3, 1e-4) == pytest.approx(0.5 * (1e-3 + 1e-4))
    assert cosine_lr(100, 100, 1e-3, 1e-4) == pytest.approx(1e-4)
    assert cosine_lr(500, 100, 1e-3, 1e-4) == pytest.approx(1e-4)
    # warm-up: linear up to base_lr, then the cosine starts from the top
    assert cosine_lr(0, 110, 1e-3, 0.0, warmup=10) == pytest.approx(1e-4)
    assert cosine_lr(9, 110, 1e-3, 0.0, warmup=10) == pytest.approx(1e-3)
    assert cosine_lr(10, 110, 1e-3, 0.0, warmup=10) == pytest.approx(1e-3)
    quarter = 0.5 * 1e-3 * (1 + math.cos(math.pi * 0.25))
    assert cosine_lr(35, 110, 1e-3, 0.0, warmup=10) == pytest.approx(quarter)


def test_cosine_lr_rejects_bad_lengths():
    with pytest.raises(UsageError, match="total"):
        cosine_lr(0, 0, 1e-3, 1e-4)
    with pytest.raises(UsageError, match="warmup"):
        cosine_lr(0, 10, 1e-3, 1e-4, warmup=11)
