# Weights & Biases: offline (wandb/offline-run-*, sync later with `wandb sync`) unless WANDB_API_KEY is set.
kind: wandb
project: safe_marl
mode: null                 # null: online with WANDB_API_KEY, else offline | online | offline | disabled
