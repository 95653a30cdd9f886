r"""A ground-truth domain: a batched, pure-torch inverted pendulum whose failure rate is cheap to know.

An inverted pendulum (angle ``theta`` from upright, rate ``omega``) is held by a saturating PD
controller plus a residual policy, and perturbed every step by one candidate of an
``11 x 11`` grid: a push ``x in [-1, 1]`` (angular acceleration ``push_scale * x``) and a motor
weakness ``d in [0, 1]`` (the torque limit shrinks to ``max_torque * (1 - weakness * d)``).

.. math::

    u &= \mathrm{clip}(-k_p \theta - k_d \omega + r\, a,\; \pm \tau_{\max} (1 - w d)) \\
    \omega' &= \omega + \Delta t\, (g \sin\theta + u + s\, x), \qquad \theta' = \theta + \Delta t\, \omega'

An episode fails when ``|theta| > fail_angle`` within ``horizon`` steps. The natural distribution
is a product of tilted marginals ``P(x) \propto e^{-tail |x|}``, ``P(d) \propto e^{-tail\, d}``:

- ``tail`` large (default 8): the **decisive** regime of Go2 and the paper: large pushes and weak
  motors are rare, and one of them fails the policy only in a vulnerable state;
- ``tail = 0``: the **accumulating** regime: uniform pushes, failures from many small pushes adding up.

With ``trip_steps = K > 0`` the motor has an overcurrent protection, a second failure mode: a
motor driven at its limit for ``K`` consecutive steps trips, and the episode fails. The policy
and the criticality model then observe the saturation streak (``observation`` gains a third
entry, ``streak / K``). Failures other than falls then come from states that only the rarer push
sequences reach (a long saturated recovery), and avoiding them takes an action that the fall
geometry does not suggest (easing off the torque for a step): the ``env=trip`` recipe.

The failure rate is set by ``push_scale`` (:func:`find_push_scale` finds the scale of a target
rate); :func:`monte_carlo_failure_rate` runs the dynamics without TorchRL on ``2^20`` episodes
per batch, so a truth over ``10^7`` episodes takes seconds. The TorchRL env (:class:`PendulumEnv`,
``batch_size [N]``, one tensor op per step for all episodes) runs the very same step function.

The criticality input is ``[theta, omega, time_left, push, weakness]``: the failure value
``V(s, a)`` of a fixed horizon depends on the steps left.

Modules: :mod:`~torchrl_crit.domains.pendulum.dynamics` (settings, ``P``, the step),
:mod:`~torchrl_crit.domains.pendulum.exact` (the Monte Carlo truth),
:mod:`~torchrl_crit.domains.pendulum.env` (the TorchRL env), :mod:`~torchrl_crit.domains.pendulum.policy`
(residual policies), :mod:`~torchrl_crit.domains.pendulum.domain` (:class:`PendulumDomain`).
"""

from torchrl_crit.domains.pendulum.domain import PendulumDomain
from torchrl_crit.domains.pendulum.dynamics import (
    TIME_LEFT,
    PendulumConfig,
    pendulum_natural,
    pendulum_step,
)
from torchrl_crit.domains.pendulum.env import PendulumEnv, PendulumPush
from torchrl_crit.domains.pendulum.exact import (
    find_push_scale,
    monte_carlo_failure_rate,
    monte_carlo_outcomes,
)
from torchrl_crit.domains.pendulum.policy import ResidualPolicyNet, linear_residual

__all__ = [
    "PendulumConfig",
    "PendulumDomain",
    "PendulumEnv",
    "PendulumPush",
    "ResidualPolicyNet",
    "TIME_LEFT",
    "find_push_scale",
    "linear_residual",
    "monte_carlo_failure_rate",
    "monte_carlo_outcomes",
    "pendulum_natural",
    "pendulum_step",
]
