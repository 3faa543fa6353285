"""Meta-World for the roved actor: the few calls the Rust side needs, with
frames and vectors passed as float32 bytes (cheap to cross into Rust)."""

import numpy as np


class Env:
    def __init__(self, task, seed, fixed_goal):
        import gymnasium as gym
        import metaworld  # noqa: F401  (registers the Meta-World/* envs)

        self.env = gym.make("Meta-World/MT1", env_name=task, seed=seed, disable_env_checker=True)
        self.fixed_goal = fixed_goal
        self.first_reset = True
        self.obs_dim = int(self.env.observation_space.shape[0])
        self.action_dim = int(self.env.action_space.shape[0])

    def _task_wrapper(self):
        e = self.env
        while e is not None and not hasattr(e, "toggle_sample_tasks_on_reset"):
            e = getattr(e, "env", None)
        return e

    def reset(self):
        obs, _ = self.env.reset()
        if self.first_reset and self.fixed_goal:
            # A new goal is sampled on each reset unless this is switched off
            # after the first one.
            self._task_wrapper().toggle_sample_tasks_on_reset(False)
        self.first_reset = False
        return obs.astype(np.float32).tobytes()

    def step(self, action):
        a = np.frombuffer(action, dtype=np.float32).astype(np.float64)
        obs, reward, terminated, truncated, info = self.env.step(a)
        return (obs.astype(np.float32).tobytes(), float(reward), bool(terminated), bool(truncated), float(info["success"]))
