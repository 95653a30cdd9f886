rounds: 2
round0_episodes: 2000       # uniform rollouts of the baseline (~18 failures at 9e-3)
episodes_per_round: 1000
stop_threshold: -1.0
control_arm: true
finetune_candidates: 1      # > 1 (not in the paper): finetunes per round and arm, the value evaluator keeps the lowest
candidate_episodes: null    # selection episodes per candidate (null: the evaluator's cap)
