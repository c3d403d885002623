# The thesis schedule: uniform random actions, fresh data each epoch, one pass (safe_marl.safety.PretrainSettings).
_target_: safe_marl.safety.PretrainSettings
epochs: 10
steps_per_epoch: 6000
eval_steps: 1500
batch_size: 256
lr: 1.0e-4
num_envs: 200              # envs stepped side by side; each collection resets, so 200 envs give 30 steps after a spawn each
seed: ${seed}
quality_steps: 3000        # fresh steps to compare the model with the exact gradients (safety/quality/...; 0: skip)
shuffle: true              # false: sequential batches in collection order (the original code, DESIGN §6 row 11)
batch_unit: env_step       # env_step (all agents' transitions of a step) | agent_step (one agent's, as the code)
optimiser: joint           # joint (one Adam, mean loss) | per_signal (one Adam per signal, as the code)
post_step_positions: false # true: inputs hold the post-step positions (the code's stored-observation bug, row 8)
