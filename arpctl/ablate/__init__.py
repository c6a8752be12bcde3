"""Ablations: specs, plans and cells (each a run folder), tables and figures, the driver of `arpctl ablate`."""
