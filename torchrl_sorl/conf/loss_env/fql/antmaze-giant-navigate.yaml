# FQL on antmaze-giant-navigate (loss=fql, the FQL authors' README); discount and q_agg: conf/ogbench/antmaze-giant-navigate.yaml.
loss:
  alpha: 10.0
