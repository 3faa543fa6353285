"""Meta-World for the roved actor: the few calls the Rust side needs, with
frames and vectors passed as float32 bytes (cheap to cross into Rust)."""

import numpy as np


class Env:
    def __init__(self, task, seed, fixed_goal, camera="", width=0, height=0):
        import gymnasium as gym
        import metaworld  # noqa: F401  (registers the Meta-World/* envs)

        render = {}
        if camera:
            render = dict(render_mode="rgb_array", camera_name=camera, width=width, height=height)
        self.env = gym.make("Meta-World/MT1", env_name=task, seed=seed, disable_env_checker=True, **render)
        self.camera = camera
        if camera:
            # One fixed look wherever frames are made (actor, labellers,
            # pretraining): no multisampling, no shadows, no reflections.
            # Shadows cost ~9x at 64 px (11 vs 94 frames/s here).
            import mujoco

            self.env.unwrapped.model.vis.quality.offsamples = 0
            viewer = self.env.unwrapped.mujoco_renderer._get_viewer("rgb_array")
            viewer.scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            viewer.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self.task = task
        self.policy = None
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

    def expert_action(self, obs):
        """The action of Meta-World's scripted expert for this task
        (`metaworld.policies`) at float32 `obs` bytes."""
        if self.policy is None:
            from metaworld.policies import ENV_POLICY_MAP

            self.policy = ENV_POLICY_MAP[self.task]()
        o = np.frombuffer(obs, dtype=np.float32).astype(np.float64)
        return np.clip(self.policy.get_action(o), -1.0, 1.0).astype(np.float32).tobytes()

    # Frames, and the state that reproduces them elsewhere.
    # A scene is what a task randomises in the model once per episode (body
    # and site placements); a state is MuJoCo's full physics state plus the
    # site positions Meta-World writes each step. Both are float64 bytes.

    def scene(self):
        m = self.env.unwrapped.model
        return np.concatenate([m.body_pos.ravel(), m.body_quat.ravel(), m.site_pos.ravel(), m.site_quat.ravel()]).tobytes()

    def state(self):
        import mujoco

        u = self.env.unwrapped
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        s = np.empty(mujoco.mj_stateSize(u.model, spec))
        mujoco.mj_getState(u.model, u.data, s, spec)
        return np.concatenate([s, u.data.site_xpos.ravel()]).tobytes()

    def frame(self):
        """The current frame, height x width x 3 uint8 bytes, upright."""
        img = self.env.render()
        if self.camera.startswith("corner"):
            # The corner cameras render rotated 180 degrees: reversing both
            # axes turns them upright (a vertical flip alone mirrors them).
            img = img[::-1, ::-1]
        return np.ascontiguousarray(img).tobytes()

    def render_state(self, scene, state):
        """The frame of another env's `scene()` and `state()`."""
        import mujoco

        u = self.env.unwrapped
        m, d = u.model, u.data
        sc = np.frombuffer(scene, dtype=np.float64)
        sizes = [m.body_pos.size, m.body_quat.size, m.site_pos.size, m.site_quat.size]
        if sc.size != sum(sizes):
            raise ValueError(f"scene of {sc.size} values, this task's model has {sum(sizes)}")
        parts = np.split(sc, np.cumsum(sizes)[:-1])
        m.body_pos[:] = parts[0].reshape(m.body_pos.shape)
        m.body_quat[:] = parts[1].reshape(m.body_quat.shape)
        m.site_pos[:] = parts[2].reshape(m.site_pos.shape)
        m.site_quat[:] = parts[3].reshape(m.site_quat.shape)
        st = np.frombuffer(state, dtype=np.float64)
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        n = mujoco.mj_stateSize(m, spec)
        if st.size != n + d.site_xpos.size:
            raise ValueError(f"state of {st.size} values, this task's model has {n + d.site_xpos.size}")
        mujoco.mj_setState(m, d, st[:n].copy(), spec)
        mujoco.mj_forward(m, d)
        d.site_xpos[:] = st[n:].reshape(d.site_xpos.shape)
        return self.frame()
