is_episodes: 200            # importance-sampled evaluation per policy
paired_episodes: 200        # uniform episodes on shared seeds per policy (MC cross-check + paired analysis)
mc_episodes: 600            # large MC run of the baseline (cross-check of its IS estimate)
routing_taus: [0.0, 0.5, 0.8]
routing_episodes: 100       # validation episodes per tau
# (sizes chosen so that the whole quick loop fits 30 min on 2 cores: ~100 Go2 steps/s)
