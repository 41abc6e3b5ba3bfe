# @package _global_
# FQL (Park, Li and Levine, "Flow Q-Learning", arXiv 2502.02538) with TorchRL's FQLLoss: loss=fql. Its settings
# and the FQL authors' defaults (github.com/seohongpark/fql: alpha 10, 10 flow steps, Adam 3e-4, no gradient
# clipping, Q loss not normalised, one Adam over all networks) are declared once in
# torchrl_sorl/trainer/config_schema.py (FQLLossSettings, from make_fql_loss's and FQLUpdater's signatures).
# An environment config still overrides what it sets (the embedded default: lr 1e-3, tau 0.02, 15k updates).
# FQL acts with its one-step policy: M (Euler steps) has no meaning, so it is evaluated at M = 1 only.
defaults:
  - /torchrl_sorl/loss_fql@_here_
