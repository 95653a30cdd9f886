lambda_aw: 1.0
lambda_bc: 1.0              # BC anchor (trust region); the paper's ManiSkill objective is offline PPO,
lambda_v: 1.0               # which the loop does not implement yet: AWAC + BC is used here
beta: 1.0
gamma: 0.95                 # the paper's ManiSkill discount
failure_reward: -1.0        # sparse failure signal at the horizon
