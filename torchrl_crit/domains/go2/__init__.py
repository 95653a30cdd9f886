"""The Go2 domain: a quadruped on a terrain of bumps (MuJoCo), in two parts.

- :mod:`~torchrl_crit.domains.go2.domain`: :class:`Go2Domain` (env factories, failure rule,
  criticality input, labels), :class:`Go2Config` and the bump distribution :func:`go2_natural`;
- :mod:`~torchrl_crit.domains.go2.terrain`: the gymnasium env :class:`Go2TerrainEnv` (imports MuJoCo).
"""

from torchrl_crit.core.lazy import lazy_exports

lazy_exports(globals(), {
    "torchrl_crit.domains.go2.domain": ["Go2Config", "Go2Domain", "go2_natural"],
    "torchrl_crit.domains.go2.terrain": ["FAILURES", "Go2TerrainConfig", "Go2TerrainEnv", "go2_model_path"],
})
