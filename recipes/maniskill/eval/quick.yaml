is_episodes: 50
paired_episodes: 50
mc_episodes: 100
routing_taus: [0.0]         # the paper's ManiSkill tau
routing_episodes: 30
is_proposal: null           # the paper's per-step wrapper for the IS episodes; {deviation_steps: 150, guard_threshold: null}:
                            # one deviation per episode, bounded weights (studies/is_proposals/README.md)
