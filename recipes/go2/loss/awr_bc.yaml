type: awr_bc                # the paper's "AWAC + BC": advantages from Monte-Carlo returns and V(s), AWR-style
lambda_aw: 1.0
lambda_bc: 1.0              # BC anchor (trust region)
lambda_v: 1.0
beta: 1.0                   # temperature of the advantage weights exp(A / beta)
gamma: 0.99
failure_reward: -1.0        # the paper's Go2 reward: 0 on success, -1 at a failure (terminal)
filter_crashes: true        # Filter-BC: the crash transitions are not imitated
crash_steps: 4              # a crash = the last 4 steps of a failed episode (the labeling rule's k)
lambda_aux: 1.0             # crash hinge-repulsion term (torchrl_crit.objectives.CrashHingeRepulsion);
hinge_margin: 0.5           # the paper names the term but gives no weight or margin: these are ours
