"""Evaluation of a finished run: Meta-World rollouts and offline metrics, the driver of `arpctl eval`."""
