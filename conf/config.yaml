# `python scripts/train.py safety=rsgsm agents=2`: the thesis protocol (DESIGN.md §4).
defaults:
  - env: reach
  - safety: none
  - collector: sync
  - loss: fused        # fused (the fast hand-fused update) | torchrl (TorchRL's DDPGLoss/TD3Loss, buffer, collector)
  - algo: iddpg
  - logger: wandb
  - /schema/train@train   # the protocol: safe_marl.training.TrainSettings's defaults; the learner's schedule is in algo
  - _self_
  - protocol: text     # text (the thesis as written) | code (as its original code ran it); see docs/design.md §6
  - override hydra/job_logging: stdout   # no <job>.log file in the run directory

agents: 2              # number of agents N in the arena
seed: 0                # seeds torch, the envs and the safety pre-training data
device: auto           # auto (cuda if available, else cpu) | cpu | cuda | cuda:1 ...
threads: 1             # torch CPU threads for stepping, the safety layer and pre-training (1 is fastest for their small ops)
update_threads: auto   # torch CPU threads for the learner's updates (batched matmuls): auto = each update on 1 thread
                       # or on this run's share of the cores (over a sweep's parallel jobs), whichever the run measures
                       # faster, so a busy machine never gets the collapsing count; an integer fixes it. Same floats either way
study: default         # names a group of runs (the wandb group and output folder): study=my_sweep
resume: null           # a checkpoint directory (or a run directory) to continue from
progress: true         # tqdm progress bars

# Run folders are <time>__<setting>__<algo>[__<protocol>]__<seed>; the setting is the safety preset plus the
# solver/iterations where they differ from the preset (rgsm-exact-it3), the protocol variant is left out for plain
# text (code, code-reward_text); sweep folders start with the zero-padded job number.
hydra:
  output_subdir: null  # no .hydra/: run.json records the settings, written only once they are all validated
  run:
    dir: outputs/${study}/${now:%Y-%m-%d_%H-%M-%S}__${safe_marl.setting:${hydra:runtime.choices.safety},${oc.select:safety.solver,null},${oc.select:safety.iterations,null},${oc.select:safety.signal_model,null}}__${safe_marl.algo:${hydra:runtime.choices.algo},${oc.select:algo.lagrangian,false},${oc.select:algo.cost_limit,null},${oc.select:algo.cost,null},${oc.select:loss.kind,null}}${safe_marl.protocol:${hydra:runtime.choices}}__${seed}
  sweep:
    dir: multirun/${study}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${safe_marl.zpad:${hydra.job.num}}__${safe_marl.setting:${hydra:runtime.choices.safety},${oc.select:safety.solver,null},${oc.select:safety.iterations,null},${oc.select:safety.signal_model,null}}__${safe_marl.algo:${hydra:runtime.choices.algo},${oc.select:algo.lagrangian,false},${oc.select:algo.cost_limit,null},${oc.select:algo.cost,null},${oc.select:loss.kind,null}}${safe_marl.protocol:${hydra:runtime.choices}}__${seed}
  job:
    chdir: false
