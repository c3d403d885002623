# Independent DDPG per agent, thesis hyperparameters (§4; DESIGN.md §3).
_target_: safe_marl.algorithms.DDPGSettings
_convert_: all
centralised: false         # true: MADDPG critics over all observations and actions
actor_hidden: [128, 64]    # ReLU hidden layers, tanh output
critic_obs_hidden: 64      # observation branch of the critic
critic_act_hidden: 64      # action branch of the critic
critic_hidden: [128, 32]   # after concatenating the branches, then one output
actor_lr: 1.0e-3
critic_lr: 1.0e-3
gamma: 0.99
polyak: 0.995              # target <- polyak * target + (1 - polyak) * online
loss_function: smooth_l1   # smooth_l1 (the original code) | l2 (the DDPG paper)
noise_std: 0.01            # additive Gaussian exploration noise
batch_size: 256
buffer_size: 1000000       # replay capacity (transitions)
start_steps: 500           # first env steps with uniform random actions (see random_start)
update_after: 2000         # updates start once the buffer holds this many transitions
updates_per_episode: 10    # thesis schedule: after each finished episode, min(length, 10) updates per agent
utd_ratio: null            # set (e.g. 0.1) to replace the thesis schedule by updates per collected transition
update_order: critic_first # critic_first: actor loss on the updated critic (original code) | simultaneous (DDPGLoss)
init: default              # default (DDPG paper) | thesis_code: the original code's odd init, on purpose (§6 row 9)
random_start: through_policy  # through_policy: via noise and safety layer | direct: executed as drawn (§6 row 12)
replay: shared             # shared: joint transitions | per_agent: each agent samples its own (§6 row 14; iddpg)
lagrangian: false          # true: the Lagrangian learner (algo=iddpg_lag / maddpg_lag): cost critics and lambda_i
cost: violations           # violations: violated signals per agent-step | failure: 1 on a hard failure's step
cost_gamma: 0.99           # the cost critic's discount
cost_limit: 7.5            # d, the episode cost each agent is held to (2.5% of a 300-step episode)
lambda_lr: 1.0e-3          # dual ascent step: lambda += lambda_lr * (mean episode cost - d), per ended episode batch
lambda_init: 0.0
lambda_kp: 0.0             # PID-Lagrangian gains (Stooke et al. 2020); 0, 0: projected dual ascent
lambda_kd: 0.0
