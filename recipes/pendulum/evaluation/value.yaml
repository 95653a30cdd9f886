# crit-eval: importance-sampled failure rate with a value criticality V(s, a)
# (torchrl_crit.evaluate.ValueFitConfig; measured in studies/is_efficiency/README.md)
rel_half_width: 0.2         # stop at a 20% relative CI half-width
confidence: 0.95
min_failures: 10
max_episodes: 100000
min_episodes: 0             # episodes before the rule may stop (0: none)
batch: 100                  # episodes per batch (stopping checks)
proposal:
  epsilon: 0.05
  kappa: value
  gate_ratio: 2.0           # P where max_a V <= 2 E_P[V]: deviate only at decisive steps
fit:                        # a fresh fit when no --criticality checkpoint is given (its episodes count)
  proxy_episodes: 200
  proxy_temperature: 0.5    # stressed P' ~ P^0.5: failures common, same dynamics
  proxy_tilt: 0.0           # env=accumulating (uniform P, which tempering leaves as it is): 5
  rounds: 2                 # mu ~ 1e-2: 600 episodes in all (14.9x vs MC); mu ~ 1e-4: rounds=3,
  round_episodes: 200       # round_episodes=300 (1,100; 553x, CIs cover 95.5%): studies/is_efficiency/README.md
  targets: bootstrap        # fitted value iteration on every round, unweighted
  bootstrap_iterations: 40
