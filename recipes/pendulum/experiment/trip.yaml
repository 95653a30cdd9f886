# @package _global_
# The env=trip study (studies/evolve_effect/README.md; chosen on seeds 0-4, the seeds it reports: in sample):
# the baseline blind to the motor's trip streak, and the finetuning settings measured
# against it by exact MC over 5 seeds x 3 rounds. Every value below deviates from the recipe's defaults
# (the decisive regime's, where these were not measured):
#   crit-evolve --recipe pendulum +experiment=trip
#   python studies/evolve_effect/evolve_effect.py --seeds 5 --rounds 3 --seed 0 --out results.json +experiment=trip
defaults:
  - override /env: trip
loop:
  rounds: 3
  round0_episodes: 8000     # 2,000 left seed 3's round 0 with one trip on one side of upright: its guided
                            # rounds never saw that side (-28% after 3 rounds)
  episodes_per_round: 4000  # round 0's 2:1 share of the merged data: 8,000 beside 1,000 per round diluted the
                            # guided data (seeds 0 / 1: -82% / -31% instead of -93% / -96%)
  finetune_candidates: 2    # the value evaluator's better of two finetunes, or the round's starting policy:
                            # guided ends the same with 1 (-95% to -97%); the control arm then ends x2.7-x7.3
                            # worse, so 2 gives both arms the same guard (a harder comparison for guided)
  candidate_episodes: 3000  # selection episodes per candidate (the evaluator's IS, V of the baseline)
collector:
  action_noise: 1.0         # the critic sees actions far from the policy's in every state (0.5: 3 of 5 seeds)
loss:
  lambda_bc: 0.1            # with inverting gradients the anchor may be 100x stronger than the recipe's
  inverting_gradients: true # the policy term's gradient past tanh's saturation (the trip streak lives there)
  candidate_samples: 16     # 16 sampled pushes per state instead of all 121 (unbiased; the step 5x cheaper)
eval:
  evaluator: true           # the candidates' judge (and every policy's IS estimate beside the exact MC)
  evaluator_max_episodes: 5000
  routing_episodes: 3000    # exact MC of a routed policy scores 121 candidates per step: ~20x dearer
  exact_routed_episodes: 10000
