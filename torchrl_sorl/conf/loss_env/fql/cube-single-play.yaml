# FQL on cube-single-play (loss=fql, the FQL authors' README); discount and q_agg: conf/ogbench/cube-single-play.yaml.
loss:
  alpha: 300.0
