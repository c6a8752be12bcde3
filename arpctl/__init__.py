"""arpctl: the reference toolkit for ARP (Aligned Refinement Policy)."""

__version__ = "0.1.0"
