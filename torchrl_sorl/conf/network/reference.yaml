# The paper's networks: actor 4 x 512 GELU (no LayerNorm), critic ensemble 4 x 512 GELU + LayerNorm: the
# defaults of network (NetworkSettings in torchrl_sorl/trainer/config_schema.py, from the modules' signatures).
