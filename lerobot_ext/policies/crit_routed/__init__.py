"""Policy type ``crit_routed``: ``configuration_crit_routed`` (the config, registered on import) and
``modeling_crit_routed`` (the policy), the file names LeRobot's factory resolves.
"""

from lerobot_ext.policies.crit_routed.configuration_crit_routed import CritRoutedConfig

__all__ = ["CritRoutedConfig"]
