"""Registers LeRobot policy type ``crit_routed`` (imported by LeRobot's plugin discovery)."""

from lerobot_ext.policies.crit_routed.configuration_crit_routed import CritRoutedConfig

__all__ = ["CritRoutedConfig"]
