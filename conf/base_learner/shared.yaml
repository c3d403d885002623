# @package _global_
# The base learner that every method of the fair baseline study shares (issue 32; docs/results/baselines.md):
# the same exploration noise, random warm-up and updates per transition for Unsafe, the safety layers and the
# Lagrangian learners, and the Lagrangian learners' structural fixes. The thesis's own protocol (protocol=text,
# protocol=code) stays as it was; select this with +base_learner=shared.
algo:
  noise_std: 0.1              # the thesis's 0.01 lets tanh actors saturate (README); 0.1 is Fujimoto et al.'s DDPG
  start_steps: 5000           # uniform random warm-up (through the safety layer where there is one)
  update_after: 5000
  utd_ratio: 0.1              # updates per collected transition, fixed (3x the thesis schedule's ~1/30): a learner
                              # that fails more (shorter episodes) gets no more updates
  # the Lagrangian learners' settings (a learner without a cost critic reads none of them)
  cost: indicator             # 1 per agent-step with any violated signal: Safety-Gymnasium's per-step cost
  failure_cost: ${algo.cost_limit}   # a hard failure spends the episode's whole budget d at once
  cost_loss_function: l2      # the cost critic's targets reach tens; smooth L1 would clip their gradient at 1
  lambda_normalise: true      # the actor minimises (-Q + lambda Q^c) / (1 + lambda)
  lambda_every: 2000          # lambda steps every 2000 transitions ...
  lambda_window: 20           # ... on the mean cost of the last 20 finished episodes ...
  lambda_warmup: 10000        # ... from transition 10000 on
train:
  steps_per_epoch: 30000      # x 10 epochs = 300k transitions, 5x the thesis's horizon: what the horizon probe
                              # asked for (docs/results/baselines_tuning.md)
  eval_steps: 6000            # 20 evaluation episodes of 300 steps, one per env
  eval_envs: 20
  eval_noisy: true            # also evaluated with the training noise
  cost_units: true            # every episode's cost logged as a count and as an indicator sum
