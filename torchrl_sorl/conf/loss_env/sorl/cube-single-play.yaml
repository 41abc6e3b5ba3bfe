# SORL on cube-single-play (loss=sorl, the reference README's settings); discount and q_agg: conf/ogbench/cube-single-play.yaml.
loss:
  q_loss_coef: 10.0
  detach_next_action: false   # with optim.optimizer_mode=reference (conf/setup/paper.yaml): the authors' update exactly
