"""Experts that track clips by search with the simulator in hand, for two-stage skills."""
