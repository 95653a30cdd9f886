is_episodes: 120000         # the paper's Go2 evaluation (run it on the Ray backend)
paired_episodes: 20000
mc_episodes: 280000         # ~280,000 rollouts to see one failure at mu ~ 1e-4
routing_taus: [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95]
routing_episodes: 5000
evaluator: false            # crit-eval's IS with the value criticality beside every policy (the evaluation group):
                            # V's fit (~900 episodes) and each policy's sequential run do not fit the quick 30 min
evaluator_refit: false      # one V, the baseline's, for every policy
evaluator_max_episodes: null # the evaluator's episode cap per policy (null: evaluation.max_episodes)
reference: null             # e.g. reference/go2_obstacles.json with perturbation=obstacles
