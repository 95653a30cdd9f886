domain: pendulum
push_scale: 30.0            # uniform pushes add up (set the rate with find_push_scale)
tail: 0.0                   # accumulating: P uniform over the 11 x 11 grid
horizon: 40
baseline: baseline.pt
actor_hidden: [32, 32]
