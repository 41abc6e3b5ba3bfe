# SORL on humanoidmaze-medium-navigate (loss=sorl, the reference README's settings); discount and q_agg: conf/ogbench/humanoidmaze-medium-navigate.yaml.
loss:
  q_loss_coef: 100.0
  detach_next_action: false   # with optim.optimizer_mode=reference (conf/setup/paper.yaml): the authors' update exactly
