# quick: one guided round vs the control arm, sized for both tasks on 2 CPU cores (~25 min).
# Episodes are split evenly over the sub-envs (StackCube, PegInsertionSide); a PegInsertionSide failure is 150 steps.
rounds: 1
round0_episodes: 100
episodes_per_round: 50
stop_threshold: -1.0
control_arm: true
finetune_candidates: 1      # > 1 (not in the paper): finetunes per round and arm, the value evaluator keeps the lowest
candidate_episodes: null    # selection episodes per candidate (null: the evaluator's cap)
