rounds: 1
round0_episodes: 200
episodes_per_round: 100
stop_threshold: -1.0
control_arm: true
