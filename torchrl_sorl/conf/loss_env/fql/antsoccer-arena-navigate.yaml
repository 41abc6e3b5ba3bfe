# FQL on antsoccer-arena-navigate (loss=fql, the FQL authors' README); discount and q_agg: conf/ogbench/antsoccer-arena-navigate.yaml.
loss:
  alpha: 10.0
