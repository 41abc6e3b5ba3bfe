# @package _global_
# FQL (Park, Li and Levine, "Flow Q-Learning", arXiv 2502.02538) with TorchRL's FQLLoss: loss=fql. The FQL
# authors' defaults (github.com/seohongpark/fql): alpha 10 (the environments set theirs), 10 flow steps, Adam
# 3e-4, no gradient clipping, Q loss not normalised, one Adam over all networks (optim.optimizer=reference).
# An environment config still overrides what it sets (the embedded default: lr 1e-3, tau 0.02, 15k updates).
# FQL acts with its one-step policy: M (Euler steps) has no meaning, so it is evaluated at M = 1 only.
loss:
  name: fql
  discount: 0.99
  q_agg: mean           # the TD target's aggregation over critics; the actor's Q term always uses the mean
  alpha: 10.0           # distillation weight (antmaze, antsoccer, pointmaze 10; humanoidmaze 30; cube, scene 300)
  flow_steps: 10        # Euler steps of the BC flow that the one-step policy is distilled from
  normalize_q_loss: false
  num_qvalue_nets: 2

optim:
  optimizer: reference  # one Adam over flow, actor and critic, target towards the pre-step critic (the FQL
                        # reference); separate: one Adam per network, target towards the updated critic
  lr: 3.0e-4
  grad_clip_norm: null

eval:
  num_steps: [1]
  sweep:
    num_steps: [1]
