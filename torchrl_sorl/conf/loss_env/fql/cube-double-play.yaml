# FQL on cube-double-play (loss=fql, the FQL authors' README); discount and q_agg: conf/ogbench/cube-double-play.yaml.
loss:
  alpha: 300.0
