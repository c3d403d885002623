# protocol=text: every row of DESIGN §6 (docs/design.md) as the thesis text states it (the defaults). Families flip with protocol/<family>=text|code.
defaults:
  - reward: text
  - clipping: text
  - geometry: text
  - observation: text
  - stored_observation: text
  - init: text
  - safety_model: text
  - learner: text
  - evaluation: text
