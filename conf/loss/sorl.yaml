# SORL's loss (Espinosa-Dice et al., arXiv 2505.22866), the reference defaults (SORL.md); the default loss=sorl.
name: sorl
discount: 0.99
q_agg: mean
q_loss_coef: 100.0
bc_flow_coef: 10.0
consistency_coef: 10.0
denoise_timesteps: 8
max_k_backprop: 8
normalize_q_loss: true
detach_next_action: true   # false: the reference's TD-target gradient into the actor (with optim.optimizer=reference,
                           # exactly the authors' update; the 40 paper task configs set both); true detaches it
num_qvalue_nets: 2
