rounds: 2
round0_episodes: 600        # uniform rollouts of the baseline that train the first criticality model
episodes_per_round: 300     # collected per round and arm (merged with all earlier rounds)
stop_threshold: -1.0        # quick scale: only stop early if the failure rate more than doubles
control_arm: true
