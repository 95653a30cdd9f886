"""LeRobot policies of torchrl-crit, one subpackage per policy type (LeRobot's layout)."""
