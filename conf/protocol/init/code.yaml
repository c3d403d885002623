# @package _global_
# Row 9, the original code's (odd) initialisation reproduced on purpose: hidden weights U(+-1/sqrt(out_features))
# for actor and critic, U(0, 1) for the constraint model; last layers U(+-0.003); biases PyTorch's default.
algo:
  init: thesis_code
safety:
  init: thesis_code
