# FQL on humanoidmaze-large-navigate (loss=fql, the FQL authors' README); discount and q_agg: conf/ogbench/humanoidmaze-large-navigate.yaml.
loss:
  alpha: 30.0
