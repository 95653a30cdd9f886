domain: pendulum
push_scale: 18.92           # as env=rare: the weak baseline fails at 1.57e-3 here (the PD alone 9.6e-4)
tail: 8.0
horizon: 40
baseline: weak_baseline.pt  # a local weakness: the best linear residual, reversed beyond |omega| 0.6
                            # (train_baseline.py --kind fast_reversed; undoing the reversal: 1.59e-4)
actor_hidden: [32, 32]
