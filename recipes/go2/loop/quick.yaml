rounds: 2
round0_episodes: 600        # uniform rollouts of the baseline that train the first criticality model
episodes_per_round: 300     # collected per round and arm (merged with all earlier rounds)
stop_threshold: -1.0        # quick scale: only stop early if the failure rate more than doubles (at the CI's
                            # favourable end: a noisy estimate of a few failures does not stop the arm)
control_arm: true
finetune_candidates: 1      # > 1 (not in the paper): finetunes per round and arm, the value evaluator keeps the lowest
candidate_episodes: null    # selection episodes per candidate (null: the evaluator's cap)
