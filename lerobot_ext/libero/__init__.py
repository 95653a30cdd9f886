"""LIBERO for torchrl-crit (mirrors ``torchrl_crit/domains``): ``env`` (lerobot's LiberoEnv from
chosen initial states, camera-free mode), ``pool`` (initial-state pools and their audit), ``demos``
(scripted expert, LIBERO-format recording), ``rollout`` (resumable runner for any LeRobot policy),
``recipe`` (``crit-libero``). Modules import LIBERO on first use.
"""
