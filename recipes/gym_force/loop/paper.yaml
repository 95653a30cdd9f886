rounds: 5
round0_episodes: 5000
episodes_per_round: 5000
stop_threshold: 0.05
control_arm: true
