type: offline_ppo           # the paper's ManiSkill objective (torchrl_crit.OfflinePPOLoss)
clip_epsilon: 0.2           # PPO's clip range; pi_old = the policy the round starts from
lambda_bc: 1.0              # BC anchor
lambda_v: 1.0               # value loss
task_weights: true          # dynamic per-task weights from each task's failure rate in the merged data
task_weight_floor: 0.1      # a task's weight is at least 0.1 x the most-failing task's
gamma: 0.95                 # the paper's ManiSkill discount
failure_reward: -1.0        # sparse failure signal at the horizon
