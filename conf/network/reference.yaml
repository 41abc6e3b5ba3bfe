# The paper's networks: actor 4 x 512 GELU (no LayerNorm), critic ensemble 4 x 512 GELU + LayerNorm.
actor_hidden: [512, 512, 512, 512]
actor_layer_norm: false
critic_hidden: [512, 512, 512, 512]
critic_layer_norm: true
