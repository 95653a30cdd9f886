domain: pendulum
push_scale: 23.71           # baseline failure rate 9.1e-3 (16.009: 1.0e-4; 18.92: 9.6e-4; find_push_scale)
tail: 8.0                   # decisive: P(x) ~ exp(-8 |x|), large pushes and weak motors are rare
horizon: 40
baseline: baseline.pt       # the PD controller alone (zero residual; train_baseline.py writes it)
actor_hidden: [32, 32]
