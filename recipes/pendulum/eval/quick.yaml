is_episodes: 2000
paired_episodes: 2000
mc_episodes: 20000          # the exact truth is monte_carlo_failure_rate (seconds for 10^6)
routing_taus: [0.0, 0.5, 0.8]
routing_episodes: 1000
