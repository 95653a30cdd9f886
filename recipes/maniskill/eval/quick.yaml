is_episodes: 50
paired_episodes: 50
mc_episodes: 100
routing_taus: [0.0]         # the paper's ManiSkill tau
routing_episodes: 30
