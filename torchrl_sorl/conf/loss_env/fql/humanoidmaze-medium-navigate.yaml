# FQL on humanoidmaze-medium-navigate (loss=fql, the FQL authors' README); discount and q_agg: conf/ogbench/humanoidmaze-medium-navigate.yaml.
loss:
  alpha: 30.0
