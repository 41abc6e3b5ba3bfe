# CPU-sized networks for the embedded default (same architecture, narrower and shallower).
actor_hidden: [256, 256, 256]
actor_layer_norm: false
critic_hidden: [256, 256, 256]
critic_layer_norm: true
