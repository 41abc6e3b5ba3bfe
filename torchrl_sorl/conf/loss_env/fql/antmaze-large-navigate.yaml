# FQL on antmaze-large-navigate (loss=fql, the FQL authors' README); discount and q_agg: conf/ogbench/antmaze-large-navigate.yaml.
loss:
  alpha: 10.0
