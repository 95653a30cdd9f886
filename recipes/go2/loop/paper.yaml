rounds: 5
round0_episodes: 20000
episodes_per_round: 20000
stop_threshold: 0.05         # DEVIATION: read at the upper end of the reduction's 95% CI (the paper: the point
                            # estimate; with 20,000 episodes per round the two agree unless failures are few)
control_arm: true
finetune_candidates: 1      # > 1 (not in the paper): finetunes per round and arm, the value evaluator keeps the lowest
candidate_episodes: null    # selection episodes per candidate (null: the evaluator's cap)
