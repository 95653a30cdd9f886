is_episodes: 100
paired_episodes: 100
mc_episodes: 200
routing_taus: [0.0]         # the paper's ManiSkill tau
routing_episodes: 50
