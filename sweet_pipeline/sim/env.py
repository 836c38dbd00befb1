"""robosuite environment construction, upright rendering, state replay and camera projection.

Rendering is the expensive part on a CPU (~25-50 ms a frame with llvmpipe against ~6 ms a control
step), so environments are made *without* camera observations and frames are rendered explicitly,
only for the simulator states that are kept.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from sweet_pipeline.tasks import TaskSpec

CAMERA_NAME = "agentview"
# robosuite's camera on the Panda's hand: Diffusion Policy's second view on robomimic; the predictor may
# observe it (``PredictorSettings.wrist_camera``), the planner never edits it
WRIST_CAMERA = "robot0_eye_in_hand"

# EGL with Mesa's llvmpipe works headless; respect a user's choice (osmesa) if already set.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


def _robosuite():
    import robosuite
    from robosuite import macros

    # Observations come out upright (OpenCV convention); our explicit renders are flipped below.
    macros.IMAGE_CONVENTION = "opencv"
    return robosuite


@dataclass(frozen=True)
class SceneVariant:
    """A scene change for held-out evaluation: material colour multipliers (each applied where the task's
    model has that material) and a light intensity scale. Geometry, physics and the task objects'
    colours (the prompts name them) stay as they are."""

    name: str
    material_tint: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    light_scale: float = 1.0


SCENES: dict[str, SceneVariant] = {
    "default": SceneVariant("default"),
    # never in training: cool dark floor and walls, warm table / bins, 60 % light
    "unseen-tinted": SceneVariant("unseen-tinted", {
        "floorplane": (0.45, 0.55, 0.85), "walls_mat": (0.55, 0.65, 0.95), "table_ceramic": (1.0, 0.78, 0.55),
        "table_mat": (1.0, 0.78, 0.55), "light-wood": (0.75, 0.55, 0.4), "dark-wood": (0.65, 0.45, 0.35)},
        light_scale=0.6),
}


def scene_variant(name: str) -> SceneVariant:
    if name not in SCENES:
        raise ValueError(f"scene {name!r}: choose one of {', '.join(SCENES)}")
    return SCENES[name]


@dataclass
class SimEnv:
    """A robosuite env plus the bits of it the pipeline needs, for one task."""

    spec: TaskSpec
    env: object
    image_size: int

    # ---- state ---------------------------------------------------------------------------
    def reset(self, seed: int) -> dict:
        """Reset to the initial state determined by ``seed`` (robosuite 1.5.1 samples object
        placements from numpy's global RNG, so seeding it is what makes resets reproducible)."""
        np.random.seed(seed)
        return self.env.reset()

    def flat_state(self) -> np.ndarray:
        return np.asarray(self.env.sim.get_state().flatten(), dtype=np.float64)

    def set_flat_state(self, state: np.ndarray) -> None:
        self.env.sim.set_state_from_flattened(np.asarray(state, dtype=np.float64))
        self.env.sim.forward()

    def observation(self) -> dict:
        return self.env._get_observations(force_update=True)

    def step(self, action: np.ndarray) -> dict:
        obs, _, _, _ = self.env.step(np.asarray(action, dtype=np.float64))
        return obs

    def success(self) -> bool:
        return bool(self.env._check_success())

    # ---- rendering -----------------------------------------------------------------------
    @contextmanager
    def scene(self, variant: SceneVariant) -> Iterator[None]:
        """Render under ``variant`` inside the block (materials tinted, lights scaled), restored after."""
        import mujoco

        model = self.env.sim.model._model
        saved = model.mat_rgba.copy(), model.light_diffuse.copy(), model.light_specular.copy()
        try:
            for name, tint in variant.material_tint.items():
                mat = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, name)
                if mat >= 0:
                    model.mat_rgba[mat, :3] *= np.asarray(tint)
            model.light_diffuse[:] *= variant.light_scale
            model.light_specular[:] *= variant.light_scale
            yield
        finally:
            model.mat_rgba[:], model.light_diffuse[:], model.light_specular[:] = saved

    def render(self, size: int | None = None, camera: str = CAMERA_NAME) -> np.ndarray:
        """RGB (H, W, 3) uint8 of ``camera`` (default agentview), upright."""
        s = size or self.image_size
        # several envs in one process each own a GL context; draw into ours
        self.env.sim._render_context_offscreen.gl_ctx.make_current()
        img = self.env.sim.render(camera_name=camera, width=s, height=s)
        return np.ascontiguousarray(img[::-1])

    def render_states(self, states: np.ndarray, size: int | None = None, camera: str = CAMERA_NAME) -> np.ndarray:
        """Re-render a sequence of flattened sim states; returns (T, H, W, 3) uint8."""
        frames = []
        for state in states:
            self.set_flat_state(state)
            frames.append(self.render(size, camera))
        return np.stack(frames)

    # ---- camera --------------------------------------------------------------------------
    def camera_matrix(self, size: int | None = None) -> np.ndarray:
        """4x4 world->pixel transform of the agentview camera (robosuite's camera utilities)."""
        from robosuite.utils.camera_utils import get_camera_transform_matrix

        s = size or self.image_size
        return np.asarray(get_camera_transform_matrix(self.env.sim, CAMERA_NAME, s, s), dtype=np.float64)

    def close(self) -> None:
        self.env.close()


def project_points(points_world: np.ndarray, camera_matrix: np.ndarray, image_size: int) -> np.ndarray:
    """World points (N, 3) -> sub-pixel (x, y) image coordinates in the upright image.

    Same maths as robosuite's ``project_points_from_world_to_camera`` but without its rounding to
    integer pixels: at 64 px a gripper displacement of one pixel matters for the arrow-or-circle
    decision. robosuite's matrix yields (u, v) for the OpenGL-flipped image; the upright image has
    column = u and row = v, which is what robosuite's function returns as (row, col) after its own
    swap; we return (x=col, y=row) as OpenCV drawing expects.
    """
    pts = np.atleast_2d(np.asarray(points_world, dtype=np.float64))
    homo = np.concatenate([pts, np.ones((len(pts), 1))], axis=1)
    pix = homo @ camera_matrix.T
    pix = pix[:, :2] / pix[:, 2:3]
    return pix.astype(np.float64)


def disable_msaa(env) -> None:
    """Turn off 4x multisampling (costly on llvmpipe). robosuite made the render context at reset
    with the model's setting, so the context is rebuilt after changing it."""
    env.sim.model._model.vis.quality.offsamples = 0
    ctx = env.sim._render_context_offscreen
    ctx.gl_ctx.make_current()
    ctx.con.free()
    ctx._set_mujoco_context_and_buffers()


# robosuite draws some object models once, at construction, from numpy's global RNG (Lift's cube
# half-size, uniform in [0.020, 0.022] m; hard_reset=False never redraws it). Unseeded, every process
# built a different cube: two runs of the data stage differed, and each closed-loop worker tested on
# a cube of its own. Every env is built from this seed instead.
MODEL_SEED = 0


def make_env(spec: TaskSpec, image_size: int = 128, msaa: bool = False, model_seed: int = MODEL_SEED) -> SimEnv:
    """Make the task's robosuite env: Panda, OSC_POSE delta (default composite controller); the
    object models robosuite randomises at construction are drawn from ``model_seed`` (the caller's
    global numpy RNG state is restored afterwards)."""
    suite = _robosuite()
    rng_state = np.random.get_state()
    np.random.seed(model_seed)
    try:
        env = _make(suite, spec, image_size)
    finally:
        np.random.set_state(rng_state)
    if not msaa:
        disable_msaa(env)
    return SimEnv(spec=spec, env=env, image_size=image_size)


def _make(suite, spec: TaskSpec, image_size: int):
    return suite.make(
        env_name=spec.env_name,
        robots="Panda",
        has_renderer=False,
        has_offscreen_renderer=True,
        use_camera_obs=False,
        use_object_obs=True,
        camera_names=CAMERA_NAME,
        camera_heights=image_size,
        camera_widths=image_size,
        control_freq=20,
        horizon=10_000,
        ignore_done=True,
        hard_reset=False,
        reward_shaping=False,
    )
