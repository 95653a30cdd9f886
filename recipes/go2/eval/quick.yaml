is_episodes: 200            # importance-sampled evaluation per policy
paired_episodes: 200        # uniform episodes on shared seeds per policy (MC cross-check + paired analysis)
mc_episodes: 600            # large MC run of the baseline (cross-check of its IS estimate)
routing_taus: [0.0, 0.5, 0.8]
routing_episodes: 100       # validation episodes per tau
# (sizes chosen so that the whole quick loop fits 30 min on 2 cores: ~100 Go2 steps/s)
evaluator: false            # crit-eval's IS with the value criticality beside every policy (the evaluation group):
                            # V's fit (~900 episodes) and each policy's sequential run do not fit the quick 30 min
evaluator_refit: false      # one V, the baseline's, for every policy
reference: null             # e.g. ../../benchmarks/reference/go2_obstacles.json with perturbation=obstacles
