# Paper-scale LIBERO recipe (4 suites x 10 tasks). Needs a GPU for the VLA; see README.md.
output_dir: outputs/libero_paper
device: cuda
pool:
  num_states: 1000
demos:
  root: null                    # or a LIBERO-format LeRobotDataset with observation.initial_state
  per_task: 50
policy:
  path: null                    # a warm-up-adapted SmolVLA folder; null trains one with train_args
  train_args: [--policy.type=smolvla, --steps=40000, --batch_size=32]
rollout:
  num_envs: 10
  cameras: true
  camera_size: 128
finetune:
  num_demos: 1000
  train_args: [--steps=40000, --batch_size=32, --policy.optimizer_lr=5e-6, --policy.scheduler_decay_lr=5e-7]
eval:
  states_per_task: 50
  runs: 3
