is_episodes: 200            # importance-sampled evaluation per policy
paired_episodes: 200        # uniform episodes on shared seeds per policy (MC cross-check + paired analysis)
mc_episodes: 600            # large MC run of the baseline (cross-check of its IS estimate)
routing_taus: [0.0, 0.5, 0.8]
routing_episodes: 100       # validation episodes per tau
# (sizes chosen so that the whole quick loop fits 30 min on 2 cores: ~100 Go2 steps/s)
evaluator: true             # crit-eval's IS with the value criticality beside every policy (the evaluation group)
evaluator_refit: false      # one V, the baseline's (900 fitting episodes), for every policy
evaluator_max_episodes: 150 # DEVIATION (quick scale): each policy's sequential run stops here (crit-eval's
                            # evaluation.max_episodes is 20,000; ~0.3 s per episode) so that the main job stays
                            # within 30 min; at 1.7% failures that is a few failures per policy, as Monte Carlo
reference: reference        # the stored Monte Carlo reference of the run's regime, where one is there: a folder
                            # beside this recipe (reference/go2_bump_grid.json for this recipe's defaults)
