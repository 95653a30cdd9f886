is_episodes: 1000
paired_episodes: 1000
mc_episodes: 5000           # the loop's TorchRL cross-check; the truth is exact_episodes below
exact_episodes: 1000000     # the truth of every evaluated policy (domain.exact_outcomes: seconds), on shared seeds
exact_routed_episodes: 50000    # a routed policy scores all 121 candidates per step: ~20x dearer per episode
routing_taus: [0.0, 0.2, 1.0]   # 0: always the finetuned policy; 1: always the baseline
routing_episodes: 30000     # validation seeds of the tau sweep (exact MC)
evaluator: true             # crit-eval's estimate of every policy (the evaluation group) beside the exact MC
evaluator_refit: false      # one V, the baseline's, proposes for every policy (unbiased for any; fit charged once)
evaluator_max_episodes: null # the evaluator's episode cap per policy (null: evaluation.max_episodes)
reference: null             # a stored MC reference of the baseline (the exact MC above is this domain's truth)
