domain: pendulum
push_scale: 15.0            # milder pushes than env=rare: falls are rare (the linear residual without a trip: 2e-6)
tail: 8.0
horizon: 40
trip_steps: 5               # a second failure mode: 5 saturated steps in a row trip the motor (the policy sees the streak)
baseline: trip_baseline.pt  # the best linear residual, blind to the streak: 1.20e-3, nearly all trips
                            # (train_baseline.py --kind trip_unaware; easing off before a trip: 3.8e-5)
actor_hidden: [32, 32]
