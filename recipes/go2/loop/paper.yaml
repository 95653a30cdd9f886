rounds: 5
round0_episodes: 20000
episodes_per_round: 20000
stop_threshold: 0.05
control_arm: true
