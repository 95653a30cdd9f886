is_episodes: 120000
paired_episodes: 20000
mc_episodes: 280000
routing_taus: [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95]
routing_episodes: 5000
