type: awr_bc                # the paper's "AWAC + BC": advantages from Monte-Carlo returns and V(s), AWR-style
lambda_aw: 1.0
lambda_bc: 1.0              # BC anchor (trust region); the paper's ManiSkill objective is offline PPO,
lambda_v: 1.0               # offline_ppo implements it (loss=offline_ppo); this is the Go2 objective
beta: 1.0
gamma: 0.95                 # the paper's ManiSkill discount
failure_reward: -1.0        # sparse failure signal at the horizon
