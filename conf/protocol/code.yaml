# protocol=code: every row of DESIGN §6 (docs/design.md) as the thesis original code ran it. Families flip with protocol/<family>=text|code.
defaults:
  - reward: code
  - clipping: code
  - geometry: code
  - observation: code
  - stored_observation: code
  - init: code
  - safety_model: code
  - learner: code
  - evaluation: code
