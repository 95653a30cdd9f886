rounds: 2
round0_episodes: 300        # uniform rollouts of the baseline that train the first criticality model
episodes_per_round: 200     # collected per round and arm (merged with all earlier rounds)
stop_threshold: 0.0         # stop when the round-over-round relative reduction falls below this
control_arm: true
