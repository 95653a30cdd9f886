type: awr_bc                # the paper's "AWAC + BC": advantages from Monte-Carlo returns and V(s), AWR-style
lambda_aw: 1.0
lambda_bc: 1.0              # BC anchor (trust region)
lambda_v: 1.0
beta: 1.0
gamma: 0.99
failure_reward: -1.0        # sparse: -1 at a failure, 0 otherwise
