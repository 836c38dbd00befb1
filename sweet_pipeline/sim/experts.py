"""Scripted experts that use privileged object state (phase controllers).

Each expert is a small state machine over the task's phases (``TaskSpec.phases``). It emits OSC_POSE
delta actions (dx, dy, dz, dax, day, daz, gripper) in [-1, 1]; robosuite scales the position part to
5 cm and the rotation part to 0.5 rad. A proportional law towards a waypoint plus small Gaussian
noise makes demonstrations differ between seeds while staying successful.

While carrying an object the position law is closed on the *object's* xy rather than the gripper's
(the object slips a little in the fingers; aiming the gripper would leave the object off target).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sweet_pipeline.data.schema import finger_opening
from sweet_pipeline.sim.env import SimEnv

POS_SCALE = 0.05  # metres per unit of position action (robosuite OSC_POSE output_max)
ROT_SCALE = 0.5  # radians per unit of rotation action
GRIPPER_OPEN, GRIPPER_CLOSED = -1.0, 1.0


def _quat_to_mat(q_xyzw: np.ndarray) -> np.ndarray:
    x, y, z, w = q_xyzw / np.linalg.norm(q_xyzw)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _mat_to_axis_angle(r: np.ndarray) -> np.ndarray:
    angle = np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2 * np.sin(angle))
    return axis * angle


def limit_speed(delta: np.ndarray, max_speed: float) -> np.ndarray:
    """An OSC position delta scaled down to at most ``max_speed`` (action units)."""
    speed = np.linalg.norm(delta)
    return delta * (max_speed / speed) if speed > max_speed else delta


def rotation_action(target_rot: np.ndarray, eef_quat_xyzw: np.ndarray) -> np.ndarray:
    """The OSC rotation delta that turns the eef toward ``target_rot`` (the experts' law)."""
    rot_err = _mat_to_axis_angle(target_rot @ _quat_to_mat(eef_quat_xyzw).T)
    return np.clip(rot_err / ROT_SCALE * 0.8, -0.5, 0.5)


def yaw_of(q_xyzw: np.ndarray) -> float:
    """Heading of a body's x-axis in the world xy-plane."""
    m = _quat_to_mat(q_xyzw)
    return float(np.arctan2(m[1, 0], m[0, 0]))


@dataclass
class ExpertStep:
    action: np.ndarray
    phase: int


@dataclass
class PhaseExpert:
    """Base phase controller: subclasses define ``waypoint()`` per phase and transition tests."""

    sim: SimEnv
    seed: int
    noise_std: float = 0.08
    gain: float = 0.9
    max_speed: float = 0.6
    phase: int = 0
    steps_in_phase: int = 0
    rng: np.random.Generator = field(init=False)
    target_rot: np.ndarray | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(10_000 + self.seed)
        self.phases = self.sim.spec.phases

    @property
    def phase_name(self) -> str:
        return self.phases[self.phase]

    finished: bool = False
    ki: float = 0.15
    integral: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def advance(self) -> None:
        if self.phase == len(self.phases) - 1:
            self.finished = True  # the last phase ran its course; the demonstration is over
        self.phase = min(self.phase + 1, len(self.phases) - 1)
        self.steps_in_phase = 0

    # subclass hooks -------------------------------------------------------------------------
    def plan(self, obs: dict) -> tuple[np.ndarray, float, bool]:
        """Return (eef position target, gripper command, phase done?) for the current phase."""
        raise NotImplementedError

    def target_yaw(self, obs: dict) -> float:
        return 0.0

    def speed_limit(self, obs: dict) -> float:
        """Largest position delta (action units) this step; subclasses slow down where precision matters."""
        return self.max_speed

    # control law ----------------------------------------------------------------------------
    def keyframe_waypoints(self, obs: dict) -> list[np.ndarray]:
        """World positions the gripper should reach at keyframes k_1..k_M, computed from the scene's
        poses in ``obs`` (object, place target): the task's spatial target in simulation, from
        which user-style cues are drawn without running the expert."""
        raise NotImplementedError

    def act(self, obs: dict) -> ExpertStep:
        eef = obs["robot0_eef_pos"]
        if self.target_rot is None:
            self.initial_rot = _quat_to_mat(obs["robot0_eef_quat"])
        self.target_rot = _rot_z(self.target_yaw(obs)) @ self.initial_rot
        target, grip, done = self.plan(obs)
        phase_now = self.phase
        if done:
            self.advance()
            self.integral = np.zeros(3)
        else:
            self.steps_in_phase += 1
        err = target - eef
        # integral term near the waypoint: OSC leaves a steady-state offset of ~1.5 cm in parts
        # of the workspace (near the base, at the reach limit) that a pure P-law never removes
        if np.linalg.norm(err) < 0.04:
            self.integral = np.clip(self.integral + err, -0.3, 0.3)
        delta = limit_speed(err / POS_SCALE * self.gain + self.integral * self.ki / POS_SCALE,
                            self.speed_limit(obs))
        delta = delta + self.rng.normal(0.0, self.noise_std, size=3)
        rot = rotation_action(self.target_rot, obs["robot0_eef_quat"])
        action = np.concatenate([np.clip(delta, -1, 1), rot, [grip]])
        return ExpertStep(action=action.astype(np.float64), phase=phase_now)


def _near(a: np.ndarray, b: np.ndarray, xy_tol: float, z_tol: float) -> bool:
    return bool(np.linalg.norm(a[:2] - b[:2]) < xy_tol and abs(a[2] - b[2]) < z_tol)


@dataclass
class PickLiftExpert(PhaseExpert):
    """Lift: approach above the cube, descend, close, lift well past robosuite's success height
    (its check fires ~4 cm up, which would make the lift keyframe nearly identical to the grasp)."""

    hover: float = 0.08
    lift_height: float = 0.16
    grasp_steps: int = 8
    # full speed (5 cm per step): at 0.6 the expert finished its grasp at step 40 (median, 47 at
    # worst) of the 48-step subgoal budget the evaluation gives, so a policy imitating it had no
    # slack and its failures were late, still-open grasps; at 1.0 the grasp ends at 32 (35 worst)
    max_speed: float = 1.0
    hold_steps: int = 4

    def plan(self, obs: dict) -> tuple[np.ndarray, float, bool]:
        eef, obj = obs["robot0_eef_pos"], obs[self.sim.spec.object_obs[0]]
        name = self.phase_name
        if not hasattr(self, "obj_start"):
            self.obj_start = obj.copy()
        if name == "approach":
            t = obj + [0, 0, self.hover]
            return t, GRIPPER_OPEN, _near(eef, t, 0.012, 0.02)
        if name == "descend":
            t = obj + [0, 0, 0.0]
            return t, GRIPPER_OPEN, _near(eef, t, 0.01, 0.008) or self.steps_in_phase > 40
        if name == "grasp":
            return eef.copy(), GRIPPER_CLOSED, self.steps_in_phase >= self.grasp_steps
        if name == "lift":
            t = np.array([self.obj_start[0], self.obj_start[1], self.obj_start[2] + self.lift_height])
            return t, GRIPPER_CLOSED, eef[2] > t[2] - 0.01 or self.steps_in_phase > 60
        # hold
        return eef.copy(), GRIPPER_CLOSED, self.steps_in_phase >= self.hold_steps

    def keyframe_waypoints(self, obs: dict) -> list[np.ndarray]:
        obj = np.asarray(obs[self.sim.spec.object_obs[0]], dtype=np.float64)
        return [obj.copy(), obj + [0, 0, self.lift_height]]


@dataclass
class PickPlaceExpert(PhaseExpert):
    """Can / Square: grasp, lift, carry (closed loop on the object's xy), lower, release, retreat."""

    hover: float = 0.08
    carry_height: float = 0.12  # above the place target's z
    grasp_steps: int = 8
    release_steps: int = 8  # at least this many steps, then until the fingers are open (below)
    # finger opening (m, fully open ~0.08) that ends the release: the release keyframe is the phase's last
    # frame, and after 9 steps the fingers were at 0.052-0.056 m, an image of a closed gripper under an
    # "open" command and cue (they pass 0.075 m 5 frames later in every Can and Square episode)
    release_open_width: float = 0.075
    release_max_steps: int = 24
    retreat_steps: int = 6
    grasp_offset_z: float = 0.0
    lower_height: float = 0.04
    place_xy_tol: float = 0.008
    empty_grip: float = 0.005  # finger qpos below this after closing = nothing between the fingers
    retries: int = 0
    # height above the grasp at which the lift hands over to the transport, which climbs the rest of the
    # way while it moves; None = lift all the way to the carry height first
    lift_clearance: float | None = None
    # A careful grasp: below ``slow_descent_height`` above the grasp point the descent is capped at
    # ``slow_descent_speed``, and the open gripper waits ``grasp_dwell_steps`` at the grasp point before
    # it closes, so an imitator whose close comes a few steps early or late still closes around the
    # object rather than centimetres above it. None / 0 = off: on Can (0.04, 4) moved success within noise
    # (docs/BENCHMARKS.md, twenty-seventh session), so no expert turns it on.
    slow_descent_height: float | None = None
    slow_descent_speed: float = 0.3
    grasp_dwell_steps: int = 0
    steps_at_grasp: int = 0

    def speed_limit(self, obs: dict) -> float:
        if self.slow_descent_height is not None and self.phase_name == "descend":
            above = obs["robot0_eef_pos"][2] - (self.grasp_point(obs)[2] + self.grasp_offset_z)
            if above < self.slow_descent_height:
                return min(self.max_speed, self.slow_descent_speed)
        return self.max_speed

    def grasp_point(self, obs: dict) -> np.ndarray:
        return obs[self.sim.spec.object_obs[0]].copy()

    def place_target(self, obs: dict) -> np.ndarray:
        """World xyz where the object's reference point should end up."""
        raise NotImplementedError

    def object_xy(self, obs: dict) -> np.ndarray:
        return obs[self.sim.spec.object_obs[0]][:2]

    def plan(self, obs: dict) -> tuple[np.ndarray, float, bool]:
        eef = obs["robot0_eef_pos"]
        name = self.phase_name
        if name == "approach":
            t = self.grasp_point(obs) + [0, 0, self.hover]
            return t, GRIPPER_OPEN, _near(eef, t, 0.01, 0.02) and self.yaw_ok(obs)
        if name == "descend":
            t = self.grasp_point(obs) + [0, 0, self.grasp_offset_z]
            self.steps_at_grasp = self.steps_at_grasp + 1 if _near(eef, t, 0.008, 0.008) else 0
            # the step budget grows by the dwell, so a slow, waiting descent is not cut short
            timed_out = self.steps_in_phase > 40 + self.grasp_dwell_steps
            return t, GRIPPER_OPEN, self.steps_at_grasp > self.grasp_dwell_steps or timed_out
        if name == "grasp":
            if self.steps_in_phase == 0:
                self.grasp_hold = eef.copy()
            return self.grasp_hold, GRIPPER_CLOSED, self.steps_in_phase >= self.grasp_steps
        carrying = name in ("lift", "transport", "lower")
        if carrying and obs["robot0_gripper_qpos"][0] < self.empty_grip and self.retries < 3:
            # fingers closed on nothing (missed or dropped): open and try again; these recoveries
            # stay in the demonstrations
            self.retries += 1
            self.phase, self.steps_in_phase = self.phases.index("approach"), 0
            return eef + [0, 0, 0.02], GRIPPER_OPEN, False
        place = self.place_target(obs)
        # Offset between gripper and object reference point, in xy, measured now (closed loop).
        carry_xy = eef[:2] + (place[:2] - self.object_xy(obs))
        if name == "lift":
            t = np.array([eef[0], eef[1], place[2] + self.carry_height])
            if self.steps_in_phase == 0:
                self.lift_start_z = float(eef[2])
            high_enough = eef[2] > t[2] - 0.015 or (self.lift_clearance is not None
                                                    and eef[2] > self.lift_start_z + self.lift_clearance)
            return t, GRIPPER_CLOSED, high_enough or self.steps_in_phase > 60
        if name == "transport":
            t = np.array([carry_xy[0], carry_xy[1], place[2] + self.carry_height])
            err = np.linalg.norm(self.object_xy(obs) - place[:2])
            arrived = err < self.place_xy_tol and abs(eef[2] - t[2]) < 0.03 and self.yaw_ok(obs)
            return t, GRIPPER_CLOSED, arrived or self.steps_in_phase > 120
        if name == "lower":
            t = np.array([carry_xy[0], carry_xy[1], place[2] + self.lower_height])
            return t, GRIPPER_CLOSED, abs(eef[2] - t[2]) < 0.01 or self.steps_in_phase > 60
        if name == "release":
            if self.steps_in_phase == 0:
                self.release_hold = eef.copy()
            opened = finger_opening(obs["robot0_gripper_qpos"]) >= self.release_open_width
            steps = self.steps_in_phase
            done = (steps >= self.release_steps and opened) or steps >= self.release_max_steps
            return self.release_hold, GRIPPER_OPEN, done
        # retreat
        return eef + [0, 0, 0.05], GRIPPER_OPEN, self.steps_in_phase >= self.retreat_steps

    def yaw_ok(self, obs: dict) -> bool:
        return True

    def keyframe_waypoints(self, obs: dict) -> list[np.ndarray]:
        grasp = self.grasp_point(obs) + [0, 0, self.grasp_offset_z]
        place = self.place_target(obs)
        # the gripper holds the object where it grasped it: keep that xy offset over the target
        xy = place[:2] + self.carried_offset(obs, grasp[:2] - self.object_xy(obs))
        lowered = np.array([xy[0], xy[1], place[2] + self.lower_height])
        return [grasp, lowered, lowered.copy()]  # release: in place (a circle cue)

    def carried_offset(self, obs: dict, offset_xy: np.ndarray) -> np.ndarray:
        """Gripper-minus-object xy offset once the object is over its target (no turn by default)."""
        return offset_xy


@dataclass
class CanExpert(PickPlaceExpert):
    """Full speed, climbing while it carries: at 0.6 and a vertical lift first the carry alone took
    124 steps (mean) of the 64 the authors budget per subgoal; now 71, the can's ~0.7 m at OSC's top
    speed (docs/BENCHMARKS.md)."""

    grasp_offset_z: float = 0.0
    max_speed: float = 1.0
    lift_clearance: float | None = 0.05
    carry_height: float = 0.20  # clear the bins' walls with the can hanging below the fingers (40/40 seeds)
    lower_height: float = 0.10
    place_xy_tol: float = 0.025  # the bin quadrant is ~10 cm wide; its centre is near the reach limit

    def place_target(self, obs: dict) -> np.ndarray:
        env = self.sim.env
        return np.asarray(env.target_bin_placements[env.object_to_id["can"]], dtype=np.float64)


@dataclass
class SquareExpert(PickPlaceExpert):
    """Square: grasp the nut's handle with the fingers across it; of the two yaws that do that,
    take the one nearer the start pose so the arm stays inside the Panda's reach."""

    grasp_offset_z: float = 0.0
    carry_height: float = 0.12
    lower_height: float = 0.0
    # 0.8: subgoals of 60 / 72 steps (mean; p90 75 / 73) where 0.6 took 65 / 86, 29/30 seeds; 1.0 failed
    # 3/30 (the yaw alignment overshoots)
    max_speed: float = 0.8

    def _handle(self) -> np.ndarray:
        sim = self.sim.env.sim
        return np.array(sim.data.site_xpos[sim.model.site_name2id("SquareNut_handle_site")])

    def grasp_point(self, obs: dict) -> np.ndarray:
        return self._handle()

    def _handle_heading(self, obs: dict) -> float:
        d = self._handle() - obs["SquareNut_pos"]
        return float(np.arctan2(d[1], d[0]))

    def _turn_to_place(self, obs: dict) -> float:
        """Yaw turn that leaves the handle pointing left, right or back towards the robot: a handle
        pointing away (+x) puts the gripper beyond the Panda's reach when the ring is over the peg.
        Multiples of 90 degrees keep the square hole aligned with the square peg."""
        heading = self._handle_heading(obs)
        goals = (np.pi / 2, np.pi, -np.pi / 2)
        turns = [float(np.angle(np.exp(1j * (g - heading)))) for g in goals]
        return min(turns, key=abs)

    def carried_offset(self, obs: dict, offset_xy: np.ndarray) -> np.ndarray:
        turn = self._turn_to_place(obs)  # the ring turns on the way (see _turn_to_place)
        c, s = np.cos(turn), np.sin(turn)
        return np.array([c * offset_xy[0] - s * offset_xy[1], s * offset_xy[0] + c * offset_xy[1]])

    def target_yaw(self, obs: dict) -> float:
        if self.phase_name in ("approach", "descend"):
            nut_yaw = yaw_of(obs["SquareNut_quat"])
            turn = self._turn_to_place(obs)
            # fingers across the handle: yaw = nut yaw (mod pi); pick the branch whose grasp and
            # place yaws both stay small, so the wrist keeps away from its joint limits
            candidates = [nut_yaw + k * np.pi for k in (-2, -1, 0, 1, 2)]
            self.grasp_yaw = min(candidates, key=lambda g: max(abs(g), abs(g + turn)))
            self.place_yaw = self.grasp_yaw + turn
            return self.grasp_yaw
        if self.phase_name == "grasp":
            return self.grasp_yaw
        return self.place_yaw

    def yaw_ok(self, obs: dict) -> bool:
        cur = _quat_to_mat(obs["robot0_eef_quat"])
        err = _mat_to_axis_angle(self.target_rot @ cur.T)
        # near the wrist's joint limits OSC leaves ~0.1 rad of yaw error; after 60 steps accept it
        return bool(np.linalg.norm(err) < 0.08 or (np.linalg.norm(err) < 0.2 and self.steps_in_phase > 60))

    def place_target(self, obs: dict) -> np.ndarray:
        sim = self.sim.env.sim
        peg = np.array(sim.data.body_xpos[self.sim.env.peg1_body_id])
        return np.array([peg[0], peg[1], peg[2]])

    def object_xy(self, obs: dict) -> np.ndarray:
        return obs["SquareNut_pos"][:2]


EXPERTS: dict[str, type[PhaseExpert]] = {
    "lift": PickLiftExpert,
    "can": CanExpert,
    "square": SquareExpert,
}


def make_expert(sim: SimEnv, seed: int, noise_std: float = 0.08, **options) -> PhaseExpert:
    """The task's scripted expert; ``options`` set its dataclass fields (e.g. the careful grasp's)."""
    return EXPERTS[sim.spec.expert](sim=sim, seed=seed, noise_std=noise_std, **options)
