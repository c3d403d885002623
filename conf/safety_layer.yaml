# Shared body of every conf/safety/*.yaml: how the layer is built and its constraint model pre-trained.
# The training script calls it with the env: build_safety_layer(env, ...) (DESIGN.md §2).
defaults:
  - /safety/pretrain@pretrain: default   # the schedule: safety/pretrain=converged picks another (conf/safety/pretrain/)
  - _self_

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
inputs: state              # state: (x, v) of each agent | positions: x only (the original code, DESIGN §6 row 10)
init: default              # default | thesis_code: hidden weights U(0, 1), as the original code (DESIGN §6 row 9)
label: null                # name on the pre-training progress bar (null: the model's name)
