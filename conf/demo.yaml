# The install check: roll out each system under a hand-written policy and print its safe rate.
#   python -m sbrl.demo                       # the defaults below
#   python -m sbrl.demo episodes=100 systems=[sde2d,rocket]
#   python -m sbrl.demo -m seed=0,1,2         # a Hydra multirun sweep
episodes: 500          # real trajectories per system (>= 1)
seed: 0
device: cpu
systems: [sde2d, cartpole, rocket, quadrotor]

hydra:
  run:
    dir: outputs/demo/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/demo/${now:%Y-%m-%d_%H-%M-%S}
