is_episodes: 300            # importance-sampled evaluation per policy
paired_episodes: 300        # uniform episodes on shared seeds per policy (MC cross-check + paired analysis)
mc_episodes: 1000           # large MC run of the baseline (cross-check of its IS estimate)
routing_taus: [0.0, 0.5, 0.8, 0.95]
routing_episodes: 150       # validation episodes per tau
