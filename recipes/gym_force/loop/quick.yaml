rounds: 2
round0_episodes: 600        # uniform rollouts of the baseline that train the first criticality model
episodes_per_round: 300     # collected per round and arm (merged with all earlier rounds)
stop_threshold: -1.0        # stop when the round-over-round relative reduction falls below this (its 95% CI's upper end)
                            # (quick scale: only stop if the failure rate more than doubles)
control_arm: true
finetune_candidates: 1      # > 1 (not in the paper): finetunes per round and arm, the value evaluator keeps the lowest
candidate_episodes: null    # selection episodes per candidate (null: the evaluator's cap)
