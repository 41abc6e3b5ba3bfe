# SORL on antmaze-large-navigate (loss=sorl, the reference README's settings); discount and q_agg: conf/ogbench/antmaze-large-navigate.yaml.
loss:
  q_loss_coef: 500.0
  detach_next_action: false   # with optim.optimizer_mode=reference (conf/setup/paper.yaml): the authors' update exactly
