domain: pendulum
push_scale: 18.92           # decisive regime at mu ~ 1e-3 (9.8e-4 exact; find_push_scale): the self-evolving study's
tail: 8.0
horizon: 40
baseline: baseline.pt
actor_hidden: [32, 32]
