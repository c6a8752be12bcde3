import pytest

from arpctl.config import RunConfig, apply_override, from_dict, to_dict
from arpctl.util.errors import UsageError


def test_override_parses_types():
    cfg = RunConfig()
    apply_override(cfg, "tokenizer.width=256")
    apply_override(cfg, "tokenizer.fsq_levels=[7,5,5,5,5]")
    apply_override(cfg, "align.temperature=0.07")
    apply_override(cfg, "train.bf16=false")
    apply_override(cfg, "head.name=flow")
    assert cfg.tokenizer.width == 256 and isinstance(cfg.tokenizer.width, int)
    assert cfg.tokenizer.fsq_levels == (7, 5, 5, 5, 5)
    assert cfg.align.temperature == pytest.approx(0.07)
    assert cfg.train.bf16 is False
    assert cfg.head.name == "flow"


@pytest.mark.parametrize("assignment", ["tokenizer.nope=1", "nosection.width=1", "tokenizer.width=abc",
                                        "train.bf16=3", "width"])
def test_bad_override_names_the_key(assignment):
    with pytest.raises(UsageError, match="--set"):
        apply_override(RunConfig(), assignment)


def test_round_trip_through_dict():
    cfg = RunConfig()
    apply_override(cfg, "tokenizer.fsq_levels=[8,6,5]")
    back = from_dict(RunConfig, to_dict(cfg))
    assert back == cfg


@pytest.mark.parametrize("assignment, message", [
    ("tokenizer.fsq_levels=[8,1,5]", "fsq-levels"),
    ("tokenizer.horizon=30", "not divisible"),
    ("head.irh_steps=0", "irh-steps"),
    ("tokenizer.quantizer=pq", "quantizer"),
])
def test_validate_rejects_bad_options(assignment, message):
    cfg = RunConfig()
    apply_override(cfg, assignment)
    with pytest.raises(UsageError, match=message):
        cfg.validate()
