"""Meta-learning and online learning (paper §3): the torch bases (:mod:`.bases`), the objectives
(:mod:`.objectives`), meta-training (:mod:`~metampc_drake.learning.training`), checkpoints (:mod:`.checkpoint`), the numpy
feature maps (:mod:`.featuremap`, :mod:`.pacejka`), the Gaussian posterior (:mod:`.posterior`),
the online Bayesian linear regression (:mod:`~metampc_drake.learning.blr`) and its change test (:mod:`.change_test`)."""
