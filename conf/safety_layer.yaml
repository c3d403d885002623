# Shared body of every conf/safety/*.yaml: how the layer is built and its constraint model pre-trained.
# The training script calls it with the env: build_safety_layer(env, ...) (DESIGN.md §2).
_target_: safe_marl.safety.build_safety_layer
_partial_: true
_convert_: all
model: rsgsm
signal_model: learned     # learned (pre-trained MLPs g) | analytic (the arena's exact linearisation, no pre-training)
solver: closed_form        # closed_form (thesis eq. 2.8-2.9, one active constraint) | exact (QP with action bounds)
iterations: 1              # rgsm only: simultaneous correction rounds n of RGSM^n
shared: true               # one set of heads for all agents (the arena is symmetric) | false: one per agent
hidden: [10, 10]           # hidden sizes of each per-signal MLP g_k
checkpoint: null           # a saved constraint model to load instead of pre-training
finetune: false            # with a checkpoint: keep pre-training it on the schedule below
save_to: null              # where to save the trained model (a path; the training run sets one)
pretrain:                  # thesis schedule: uniform random actions, fresh data each epoch, one pass
  _target_: safe_marl.safety.PretrainSettings
  epochs: 10
  steps_per_epoch: 6000
  eval_steps: 1500
  batch_size: 256
  lr: 1.0e-4
  num_envs: 200            # envs stepped side by side while collecting (same number of transitions)
  seed: ${seed}
