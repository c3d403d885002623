"""Env helpers shared by the arena tests."""

from safe_marl.envs import ReachEnv


def make(backend="torch", n_agents=2, num_envs=1, **kw):
    return ReachEnv(n_agents=n_agents, num_envs=num_envs, backend=backend, seed=kw.pop("seed", 0), **kw)


def scripted_rollout(env, actions):
    """Roll ``env`` with a fixed action sequence ``(T, B, N, 2)``, auto-resetting finished envs."""
    step = iter(actions)

    def policy(td):
        td["agents", "action"] = next(step).clone()
        return td

    return env.rollout(actions.shape[0], policy, break_when_any_done=False)
