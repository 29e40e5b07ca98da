"""Scripted Fetch experts that act on ``observation.state`` alone (see :mod:`.tasks`).

A Fetch action is ``[dx, dy, dz, gripper]`` in [-1, 1]: the mocap target of the gripper
moves by ``0.05 m`` per unit, and the gripper opens for positive and closes for negative
values. Every expert is a proportional controller toward a phase-dependent target point
(:meth:`FetchExpert._toward`); the phases are:

* Reach: the goal.
* Push / Slide: above the point behind the object (on the far side from the goal), down to
  the table, then through the object toward the goal; back to the first phase if the object
  leaves the pushing line. Slide stops pushing once the puck runs fast enough to reach the goal
  (its speed is estimated from consecutive positions, so no velocity term is needed).
* PickAndPlace: above the object with the gripper open, down around it, close, carry to the
  goal; back to the first phase if the object slips out.
"""

from __future__ import annotations

import numpy as np

from .tasks import TaskSpec


class FetchExpert:
    """Expert for one Fetch task; call :meth:`reset` at every episode start.

    Args:
        spec: the task (its ``family`` must be ``"fetch"``).
        gain: proportional gain (action units per metre of error).
        max_speed: bound on each motion command (1.0: the full 5 cm per step); slower
            experts give longer, smoother demonstrations.
        state_velocities: whether the states it is given hold the velocity terms.
    """

    #: Gripper command while it should be open / closed.
    OPEN, CLOSED = 1.0, -1.0

    def __init__(
        self, spec: TaskSpec, gain: float = 10.0, max_speed: float = 1.0, state_velocities: bool = True
    ) -> None:
        if spec.family != "fetch":
            raise ValueError(
                f"No scripted expert for {spec.task_id}: only the Fetch tasks have one "
                "(record Adroit with --expert=random)."
            )
        self.spec = spec
        self.kind = spec.task_id.removeprefix("Fetch").split("-")[0].removesuffix("Dense")
        if not 0.0 < max_speed <= 1.0:
            raise ValueError(f"max_speed must be in (0, 1], got {max_speed}.")
        self.gain = gain
        self.max_speed = max_speed
        self.obs_dim = spec.state_size(state_velocities) - 6
        self.reset()

    def reset(self) -> None:
        self.phase = "above"
        self.hold = 0
        self._previous_object: np.ndarray | None = None

    # -- state decoding --------------------------------------------------------------------
    def _parts(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        state = np.asarray(state, dtype=np.float64)
        grip = state[0:3]
        obj = state[3:6] if self.kind != "Reach" else None
        goal = state[self.obs_dim : self.obs_dim + 3]
        return grip, obj, goal

    def _toward(self, grip: np.ndarray, target: np.ndarray, gripper: float) -> np.ndarray:
        move = np.clip(self.gain * (target - grip), -self.max_speed, self.max_speed)
        return np.array([*move, gripper], dtype=np.float32)

    # -- policies --------------------------------------------------------------------------
    def __call__(self, state: np.ndarray) -> np.ndarray:
        grip, obj, goal = self._parts(state)
        if obj is None:
            return self._toward(grip, goal, 0.0)
        previous, self._previous_object = self._previous_object, obj.copy()
        if self.kind == "PickAndPlace":
            return self._pick_and_place(grip, obj, goal)
        velocity = np.zeros(3) if previous is None else obj - previous  # metres per step
        return self._push(grip, obj, goal, velocity=velocity)

    def _push(self, grip: np.ndarray, obj: np.ndarray, goal: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        to_goal = goal[:2] - obj[:2]
        dist = float(np.linalg.norm(to_goal))
        direction = to_goal / max(dist, 1e-6)
        behind = np.array([*(obj[:2] - 0.06 * direction), obj[2]])
        above = behind + np.array([0.0, 0.0, 0.06])
        offset = grip[:2] - obj[:2]
        lateral = abs(offset[0] * direction[1] - offset[1] * direction[0])
        along = -float(offset @ direction)  # > 0: the gripper is behind the object
        if self.phase == "push" and (lateral > 0.02 or along < 0.0 or along > 0.1):
            self.phase = "above"
        if self.phase == "above":
            far = float(np.linalg.norm(grip[:2] - above[:2]))
            if far < 0.01:
                self.phase = "down"
            if grip[2] < obj[2] + 0.03 and far > 0.03:  # lift before moving over the object
                return self._toward(grip, np.array([grip[0], grip[1], above[2]]), self.CLOSED)
            return self._toward(grip, above, self.CLOSED)
        if self.phase == "down":
            if abs(grip[2] - obj[2]) < 0.01:
                self.phase = "push"
            return self._toward(grip, behind, self.CLOSED)
        if self.kind == "Slide":
            # The puck slides on: stop pushing once its speed (per step) covers the rest.
            speed = float(np.linalg.norm(velocity[:2]))
            if speed * 12.0 >= dist:
                return self._toward(grip, grip, self.CLOSED)
        target = np.array([*(obj[:2] + 0.05 * direction), obj[2]])
        return self._toward(grip, target, self.CLOSED)

    def _pick_and_place(self, grip: np.ndarray, obj: np.ndarray, goal: np.ndarray) -> np.ndarray:
        above = obj + np.array([0.0, 0.0, 0.06])
        if self.phase == "carry" and np.linalg.norm(obj - grip) > 0.03:
            self.phase = "above"
        if self.phase == "above":
            if np.linalg.norm(grip[:2] - obj[:2]) < 0.01 and abs(grip[2] - above[2]) < 0.02:
                self.phase = "down"
            return self._toward(grip, above, self.OPEN)
        if self.phase == "down":
            if np.linalg.norm(grip - obj) < 0.01:
                self.phase, self.hold = "close", 0
            return self._toward(grip, obj, self.OPEN)
        if self.phase == "close":
            self.hold += 1
            if self.hold >= 3:
                self.phase = "carry"
            return self._toward(grip, obj, self.CLOSED)
        return self._toward(grip, goal, self.CLOSED)


class RandomExpert:
    """Uniform random actions in the action box (any env; e.g. Adroit or LIBERO smoke tests)."""

    def __init__(self, low: np.ndarray, high: np.ndarray, rng: np.random.Generator) -> None:
        self.low = np.broadcast_to(np.asarray(low, dtype=np.float64), np.shape(high))
        self.high = np.asarray(high, dtype=np.float64)
        self.rng = rng

    def reset(self) -> None:
        pass

    def __call__(self, observation: object) -> np.ndarray:
        return self.rng.uniform(self.low, self.high).astype(np.float32)


class FetchStateExpert:
    """A :class:`FetchExpert` fed from an env observation (``agent_pos``, padding removed)."""

    def __init__(self, expert: FetchExpert, state_dim: int) -> None:
        self.expert = expert
        self.state_dim = state_dim

    def reset(self) -> None:
        self.expert.reset()

    def __call__(self, observation: dict) -> np.ndarray:
        return self.expert(np.asarray(observation["agent_pos"])[: self.state_dim])


class MetaWorldExpert:
    """MetaWorld's own scripted policy for the task of one LeRobot ``MetaworldEnv``.

    LeRobot's wrapper keeps only the first four values of MetaWorld's 39-D observation
    (``agent_pos``), while the scripted policies (``metaworld.policies``, chosen by LeRobot's
    ``TASK_POLICY_MAPPING`` as ``env.expert_policy``) read all 39; the wrapper's
    observation formatting is therefore wrapped to keep the raw vector it formats.
    """

    def __init__(self, env: object) -> None:
        policy = getattr(env, "expert_policy", None)
        if policy is None or not hasattr(env, "_format_raw_obs"):
            raise ValueError(f"{type(env).__name__} is not LeRobot's MetaworldEnv (no expert_policy).")
        self.policy = policy
        self.raw: np.ndarray | None = None
        format_raw = env._format_raw_obs

        def keep_raw(raw_obs: np.ndarray):
            self.raw = np.asarray(raw_obs, dtype=np.float64)
            return format_raw(raw_obs)

        env._format_raw_obs = keep_raw

    def reset(self) -> None:
        pass

    def __call__(self, observation: object) -> np.ndarray:
        if self.raw is None:
            raise RuntimeError("MetaWorldExpert: reset the environment before asking for an action.")
        return np.clip(np.asarray(self.policy.get_action(self.raw), dtype=np.float32), -1.0, 1.0)
