"""Meta-World for the roved actor: the few calls the Rust side needs, with
frames and vectors passed as float32 bytes (cheap to cross into Rust)."""

import numpy as np


# Meshes with at most this many faces are drawn as they are.
SIMPLIFY_ABOVE_FACES = 500


def simplified_meshes(model, detail):
    """A copy of `model` whose meshes of more than SIMPLIFY_ABOVE_FACES faces
    keep `detail` of their faces, and the ids of the meshes changed (quadric edge collapse, deterministic),
    with smooth vertex normals. Only for drawing: uploaded into a render
    context, it changes what frames show and nothing the physics computes
    (the env steps its own model). Software rendering costs time per
    triangle, and the Sawyer arm's meshes hold 66,539 of a scene's ~68,000
    triangles, most of them smaller than a pixel at 64 px. A mesh whose
    simplification would not fit its slots in the model is left as it is."""
    import copy

    import fast_simplification

    out, changed = copy.copy(model), []
    for i in range(model.nmesh):
        va, vn = model.mesh_vertadr[i], model.mesh_vertnum[i]
        fa, fn = model.mesh_faceadr[i], model.mesh_facenum[i]
        if fn <= SIMPLIFY_ABOVE_FACES or model.mesh_texcoordnum[i] > 0:
            continue  # small, or textured (its texture coordinates would not follow)
        verts = model.mesh_vert[va : va + vn].astype(np.float64)
        faces = model.mesh_face[fa : fa + fn].astype(np.int64)
        v, f = fast_simplification.simplify(verts, faces, target_reduction=1.0 - detail)
        if len(v) > min(vn, model.mesh_normalnum[i]) or len(f) > fn or len(f) == 0:
            continue
        face_normal = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        normals = np.zeros_like(v)
        for k in range(3):
            np.add.at(normals, f[:, k], face_normal)
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        na = model.mesh_normaladr[i]
        out.mesh_vert[va : va + len(v)] = v
        out.mesh_vertnum[i] = len(v)
        out.mesh_normal[na : na + len(v)] = normals
        out.mesh_normalnum[i] = len(v)
        out.mesh_face[fa : fa + len(f)] = f
        out.mesh_facenormal[fa : fa + len(f)] = f
        out.mesh_facenum[i] = len(f)
        changed.append(i)
    return out, changed


class Env:
    def __init__(self, task, seed, fixed_goal, camera="", width=0, height=0, mesh_detail=1.0):
        import gymnasium as gym
        import metaworld  # noqa: F401  (registers the Meta-World/* envs)

        if not 0.0 < mesh_detail <= 1.0:
            raise ValueError(f"mesh detail {mesh_detail}: must be above 0 and at most 1 (1: meshes as they are)")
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
            if mesh_detail < 1.0:
                viewer.make_context_current()
                simple, changed = simplified_meshes(self.env.unwrapped.model, mesh_detail)
                for i in changed:
                    mujoco.mjr_uploadMesh(simple, viewer.con, i)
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
