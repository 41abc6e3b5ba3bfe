# FQL on scene-play (loss=fql, the FQL authors' README); discount and q_agg: conf/ogbench/scene-play.yaml.
loss:
  alpha: 300.0
