# The reach arena of the thesis (DESIGN.md §1); every value is the thesis text's (protocol=text).
# Rows n refer to DESIGN.md §6 (thesis text vs original code); defaults live in safe_marl.envs.ArenaParams.
_target_: safe_marl.envs.ReachEnv
_convert_: all
n_agents: ${agents}
backend: torch             # torch (batched, any device) | pybullet (the simulator of record, CPU); same trajectories
num_envs: 20               # envs batched in one instance (training steps are counted over all of them)
device: cpu
seed: ${seed}
render_mode: null          # null | rgb_array | human (PyBullet GUI)
render_size: [240, 240]    # (height, width) of env.render() images
dt: 0.01                   # x' = x + dt * v, v = clip(a, -1, 1) (or a, see clip_actions)
agent_size: 0.1            # side of each agent's cube
separation: 0.1            # minimum per-axis distance between two agents (separation signals)
safe_box: [0.1, 0.9]       # row 3: box signals low - x <= 0 and x - high <= 0 per axis (code: [0.05, 0.95])
target_box: [0.2, 0.8]     # the target spawns uniformly here
target_noise_std: 0.05     # Gaussian noise on the observed target, fresh each step, drawn per agent
respawn_every: 50          # period of the target's respawn, in steps
max_steps: 300             # episodes are truncated here
reward: absolute           # row 1: absolute max(1 - 10 d^2, 0) | delta r_t - r_{t-1} (code)
terminate_on: [boundary]   # any of boundary (centre leaves [0,1]^2), collision (cubes overlap), constraint (a signal > 0)
clip_actions: true         # row 2: true v = clip(a, -1, 1) | false v = a, any finite action (code)
spawn: separated           # row 4: separated (safe box, no signal violated) | uniform (each agent independently; code)
respawn: every             # row 5: every (each respawn_every-th step) | window (each step t, t mod respawn_every < respawn_window; code)
respawn_window: 10         # row 5: steps 0-9, 50-59, ... under respawn=window
reset_zero_step: false     # row 6: true: reset ends with one zero-action step, before the step clock starts (code)
observe_velocity: true     # row 7: true (x, v) of each agent in the observation | false positions only (code)
