# CPU-sized networks for the embedded default (the reference architecture, narrower and shallower).
actor_hidden: [128, 128, 128]
actor_layer_norm: false
critic_hidden: [128, 128, 128]
critic_layer_norm: true
