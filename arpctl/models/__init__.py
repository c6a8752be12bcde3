"""Networks: layers, the Stage I tokenizer, encoders, the Stage II prior and the policies."""

from __future__ import annotations


def build_policy(cfg, meta, skill=None):
    """The Stage II bundle `cfg.policy` names: ARP on top of a Stage I `skill` model, or the plain BC baseline."""
    if cfg.policy == "bc":
        from arpctl.models.bc import BCPolicy

        return BCPolicy(cfg, meta)
    from arpctl.models.policy import ARPPolicy, SkillModel

    return ARPPolicy(cfg, meta, skill if skill is not None else SkillModel(cfg, meta))
