type: failure_critic_bc     # DPG through a fitted failure critic Q(s, x, a) + BC anchor (TD3+BC-style; objectives.FailureCriticBCLoss)
lambda_q: 1.0
lambda_bc: 0.001            # measured on the pendulum only (studies/evolve_effect/README.md); not tuned here
log_failure: false          # minimise E[U] / sg(E[U]) (log U: 41% at the same settings)
inverting_gradients: false  # the policy term's gradient through tanh (true: inverting gradients, Hausknecht and Stone 2016)
normalize: true             # scale-free step (false: E[U] itself; both arms then gain alike on the pendulum, studies/evolve_effect/README.md)
candidate_samples: 64       # DEVIATION from the pendulum (exact sum): U = E_P[Q] from 64 draws per state of
                            # (1 - rho) P + rho uniform, weighted P / q (unbiased); the exact sum over the
                            # 10^4 bumps cost 36 s per gradient step (benchmarks/README.md, the failure critic's step)
candidate_uniform_share: 0.5  # rho: half the draws uniform over the bumps, so the tall ones (0.1% of P in
                            # perturbation=rare / obstacles) are 20-27% of the draws, each weighted <= 2
qvalue_hidden: [64, 64]
target_update_interval: 50  # hard target updates (fitted Q iteration: >= horizon of them in the warmup)
sampling: uniform           # Q conditions on the perturbation: no likelihood ratio needed
failure_reward: -1.0        # (read by finetune for the unused value target)
gamma: 0.99
