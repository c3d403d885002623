# The reach arena of the thesis (DESIGN.md §1); every value is the thesis default.
_target_: safe_marl.envs.ReachEnv
_convert_: all
n_agents: ${agents}
backend: torch             # torch (batched, any device) | pybullet (the simulator of record, CPU); same trajectories
num_envs: 20               # envs batched in one instance (training steps are counted over all of them)
device: cpu
seed: ${seed}
render_mode: null          # null | rgb_array | human (PyBullet GUI)
render_size: [240, 240]    # (height, width) of env.render() images
dt: 0.01                   # x' = x + dt * clip(a, -1, 1)
agent_size: 0.1            # side of each agent's cube
separation: 0.1            # minimum per-axis distance between two agents (separation signals)
safe_box: [0.1, 0.9]       # box signals: low - x <= 0 and x - high <= 0 per axis
target_box: [0.2, 0.8]     # the target spawns uniformly here
target_noise_std: 0.05     # Gaussian noise on the observed target, fresh each step
respawn_every: 50          # the target moves every this many steps
max_steps: 300             # episodes are truncated here
reward: absolute           # absolute: max(1 - 10 d^2, 0) | delta: its change over the step
terminate_on: [boundary]   # any of boundary (centre leaves [0,1]^2), collision (cubes overlap), constraint (a signal > 0)
