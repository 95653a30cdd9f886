# Tiny LIBERO recipe: two libero_object tasks, a state-based ACT, CPU only (CI runs it).
# Every deviation from the paper scale (paper.yaml) is a size, never a different procedure.
tasks: [libero_object/0, libero_object/5]   # the scripted expert's tasks (pick X, place in basket)
output_dir: outputs/libero_tiny
criticality_epochs: 30          # paper preset: 200
pool:
  num_states: 10                # paper: ~1,000 per task (7 train + 3 validation; 16 took 4 min longer in CI)
  validation_fraction: 0.3
demos:
  root: recipes/libero/baseline_demos   # the 46 expert demos the baseline was trained on (train_baseline.py):
  repo_id: local/libero_baseline_demos  # the paper's warm-up BC round uses all demos, so stats match
policy:
  path: recipes/libero/baseline  # shipped: train_baseline.py (ACT on 25 expert demos per task)
rollout:
  num_envs: 4
  cameras: false                # the baseline is state-based (no images): ~10x faster
  episode_length: 150           # lerobot's libero_object limit: 280 (the baseline succeeds in ~105 steps)
finetune:
  num_demos: 8                  # paper: ~1,000
  train_args: [--steps=4, --batch_size=8, --num_workers=0, --save_freq=4, --log_freq=2]
eval:
  states_per_task: 2            # paper: all 50 official states
  runs: 1                       # paper: 3
