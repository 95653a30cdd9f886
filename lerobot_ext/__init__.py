"""LeRobot side of torchrl-crit: demonstration selection, samplers, routed policy, hub export.

Builds on :mod:`torchrl_crit.core` only (never on the TorchRL adapters).
"""
