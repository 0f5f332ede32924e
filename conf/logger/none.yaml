# no logger: the logged values are still kept (checkpoint, curves.png); csv, tensorboard and wandb
# are TorchRL's own logger configs (torchrl.trainers.algorithms.configs.logging), selected by name
_target_: null
