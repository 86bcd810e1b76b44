"""Learning: the IPPO trainer (:mod:`~ippo_ctrl.training.rl.trainer`), its configuration and the paper's
evaluation protocol (:mod:`~ippo_ctrl.training.rl.evaluate`). Imports torch; import each module directly."""
