"""Training on top of the deployable core: the Gymnasium envs (:mod:`~ippo_ctrl.training.envs`), the IPPO
trainer and evaluation (:mod:`~ippo_ctrl.training.rl`), the reward and the paper's experiment grid
(:mod:`~ippo_ctrl.training.experiments`). It may import anything (torch, gymnasium, the simulators); nothing
in the core imports it."""
