backend: csv                # torchrl.record.loggers: csv | tensorboard | wandb
