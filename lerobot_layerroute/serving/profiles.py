"""Benchmark conventions as named profiles (``lerobot-layerroute-serve --profile NAME``).

A profile is for clients that expect the **server** to apply a simulator's conventions (vla-eval's
benchmarks, openpi-style clients sending raw simulator observations). StarVLA's own evaluator
clients (SimplerEnv ``ModelClient``, RoboCasa-GR1 ``PolicyWarper``) expect the model's raw,
un-normalised actions and convert them themselves: serve them without a profile, or the
conversions are applied twice (issue 21).

A profile is applied inside :class:`~.policy.ServedPolicy`, hence for every protocol: its
observation transform runs before the key mapping (``--camera-map``/``--state-key``) and
validation, its action transform after the checkpoint's postprocessor. Options are set with
``--profile-option KEY=VALUE`` (repeatable). Every transform is written so that a client which
already applied the same convention (vla-eval's benchmarks do, see below) gets the same result.

``libero``
    LIBERO (Liu et al., 2023, github.com/Lifelong-Robot-Learning/LIBERO) on robosuite, as in
    openpi's ``examples/libero/main.py`` (github.com/Physical-Intelligence/openpi) and vla-eval's
    ``vla_eval/benchmarks/libero`` (github.com/allenai/vla-evaluation-harness):

    * robosuite renders the 256x256 ``agentview_image`` / ``robot0_eye_in_hand_image`` upside
      down; openpi's client and LeRobot-format LIBERO datasets flip them on both axes
      (``img[::-1, ::-1]``, a 180 degree rotation). ``flip=raw`` (default) flips those two raw
      robosuite keys only (clients such as openpi's and vla-eval's send already flipped frames
      under other names), ``flip=all`` every image, ``flip=none`` none;
    * the 8-D state ``[eef_pos (3), axis-angle of eef_quat (3), gripper_qpos (2)]`` is built from
      raw ``robot0_eef_pos``, ``robot0_eef_quat`` (x, y, z, w) and ``robot0_gripper_qpos`` when a
      client sends those, with robosuite's ``quat2axisangle`` (no antipodal flip, as openpi);
    * the 7-D action's gripper acts by its sign: binarised to -1 (open) / +1 (close), as
      vla-eval's LIBERO benchmark does before ``env.step`` (the OSC controller expects +-1).

``simplerenv-widowx`` / ``simplerenv-google``
    SimplerEnv (Li et al., 2024, github.com/simpler-env/SimplerEnv) as its reference policies do
    (``simpler_env/policies/{rt1,octo}``) and as vla-eval's ``vla_eval/benchmarks/simpler``
    expects; StarVLA's SimplerEnv client (github.com/starVLA/starVLA ``examples/SimplerEnv``)
    does the same conversions itself, so it is served without this profile:

    * one primary image (vla-eval: ``images["primary"]``; SimplerEnv's
      ``get_image_from_maniskill2_obs_dict``), put on the checkpoint's first camera if no
      ``--camera-map`` names it;
    * the 8-D state ``[position (3), quaternion w, x, y, z (4), gripper (1)]`` (ManiSkill2's
      ``agent.eef_pos``, vla-eval's ``states``) goes to ``observation.state``;
    * the arm controller (``arm_pd_ee_target_delta_pose_align2``) reads the rotation delta as an
      axis-angle vector (``Rotation.from_rotvec``); checkpoints trained on Bridge/Fractal (OXE)
      predict Euler roll-pitch-yaw, which SimplerEnv's RT-1/Octo policies turn into axis-angle
      with ``transforms3d.euler.euler2axangle`` (static x-y-z axes). ``rotation=euler`` (default)
      converts likewise, ``rotation=axis_angle`` passes the delta through;
    * WidowX: binary gripper, ``open_gripper > 0.5`` -> +1 (open), else -1 (close)
      (``2.0 * (open_gripper > 0.5) - 1.0`` in SimplerEnv's Octo policy; vla-eval ``binary``);
    * Google robot: a *relative* gripper command that sticks: once ``|command| > 0.5`` it is
      repeated for ``sticky_repeat`` (15) steps, as SimplerEnv's RT-1/Octo policies and vla-eval's
      ``sticky`` mode do. ``gripper_command=difference`` (default) is Octo's
      ``previous_open - current_open`` (0 on the first step); ``gripper_command=absolute`` is
      vla-eval's / StarVLA's ``-(2 * open - 1)``. The sticky state is per episode (per batch row)
      and is cleared by the ``reset`` / ``episode_start`` controls; within one action chunk only
      the first ``n_action_steps`` actions (those a client executes) advance it;
    * ``gripper=raw`` leaves the gripper as the checkpoint predicts it, for harnesses that convert
      it themselves (vla-eval's SimplerEnv benchmark applies ``gripper_mode: binary|sticky`` to the
      ``[0, 1]`` open amount; binarising twice is harmless, sticking twice is not).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from lerobot.utils.rotation import Rotation

STATE_FEATURE = "observation.state"


# -- rotations -----------------------------------------------------------------------------
def quat_xyzw_to_axis_angle(quat: Sequence[float]) -> np.ndarray:
    """robosuite's ``quat2axisangle`` (x, y, z, w): ``axis * angle``, angle in [0, 2 pi), no antipodal flip."""
    q = np.asarray(quat, dtype=np.float64).copy()
    q[3] = min(max(q[3], -1.0), 1.0)
    den = math.sqrt(1.0 - q[3] * q[3])
    if math.isclose(den, 0.0):
        return np.zeros(3)
    return q[:3] * 2.0 * math.acos(q[3]) / den


def quat_wxyz_to_axis_angle(quat: Sequence[float]) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> rotation vector with angle in [0, pi] (shortest rotation)."""
    w, x, y, z = (float(v) for v in quat)
    return Rotation.from_quat(np.array([x, y, z, w])).as_rotvec()


def euler_to_axis_angle(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """``transforms3d.euler.euler2axangle(roll, pitch, yaw)`` (axes ``sxyz``) as ``axis * angle``.

    Static x-y-z: ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.
    """
    about = [Rotation.from_rotvec(angle * np.eye(3)[axis]) for axis, angle in enumerate((roll, pitch, yaw))]
    return (about[2] * about[1] * about[0]).as_rotvec()


# -- grippers ------------------------------------------------------------------------------
@dataclass
class StickyGripper:
    """SimplerEnv's Google-robot relative gripper (RT-1/Octo policies): once a command exceeds
    0.5 in magnitude it is held for ``repeat`` steps, then released to 0."""

    repeat: int = 15
    command: str = "difference"  # or "absolute"
    on: bool = False
    value: float = 0.0
    count: int = 0
    previous: float | None = None

    def step(self, open_amount: float) -> float:
        if self.command == "difference":
            relative = 0.0 if self.previous is None else self.previous - open_amount
            self.previous = open_amount
        else:
            relative = -(2.0 * open_amount - 1.0)
        if abs(relative) > 0.5 and not self.on:
            self.on, self.value = True, relative
        if self.on:
            self.count += 1
            relative = self.value
        if self.count == self.repeat:
            self.on, self.count, self.value = False, 0, 0.0
        return float(relative)

    def copy(self) -> StickyGripper:
        return StickyGripper(self.repeat, self.command, self.on, self.value, self.count, self.previous)


def binarize_sign(gripper: np.ndarray) -> np.ndarray:
    """LIBERO: ``-1`` where ``gripper < 0`` else ``+1``."""
    return np.where(np.asarray(gripper) < 0.0, -1.0, 1.0)


def binarize_open(gripper: np.ndarray) -> np.ndarray:
    """SimplerEnv WidowX: ``+1`` (open) where ``gripper > 0.5`` else ``-1`` (close)."""
    return np.where(np.asarray(gripper) > 0.5, 1.0, -1.0)


# -- profiles ------------------------------------------------------------------------------
@dataclass(frozen=True)
class ProfileContext:
    """What a profile knows of the checkpoint and the key mapping."""

    camera_keys: tuple[str, ...]
    state_feature: str | None
    mapped_senders: frozenset[str] = frozenset()  # --camera-map / --state-key sender keys


def _flip_180(image: Any) -> Any:
    if not isinstance(image, np.ndarray) or image.ndim != 3:
        return image  # validation reports it
    if image.shape[-1] in (1, 3, 4):  # HWC
        return np.ascontiguousarray(image[::-1, ::-1])
    return np.ascontiguousarray(image[:, ::-1, ::-1])


@dataclass
class Profile:
    """Identity profile; subclasses override the hooks."""

    name: str = field(default="none", init=False)
    action_dim: int | None = field(default=None, init=False)

    def check(self, action_dim: int) -> None:
        if self.action_dim is not None and action_dim != self.action_dim:
            raise ValueError(
                f"--profile {self.name} expects a {self.action_dim}-D action, the checkpoint's is {action_dim}-D"
            )

    def transform_observation(
        self, observation: Mapping[str, Any], context: ProfileContext
    ) -> dict[str, Any]:
        return dict(observation)

    def transform_actions(self, actions: np.ndarray, n_executed: int | None = None) -> np.ndarray:
        """``(B, T, D)`` postprocessed actions -> the benchmark's controller convention."""
        return actions

    def reset(self) -> None:
        pass


@dataclass
class LiberoProfile(Profile):
    flip: str = "raw"  # raw | all | none

    RAW_IMAGES = ("agentview_image", "robot0_eye_in_hand_image")
    RAW_STATE = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")

    def __post_init__(self) -> None:
        self.name, self.action_dim = "libero", 7
        if self.flip not in ("raw", "all", "none"):
            raise ValueError(f"libero: flip must be raw, all or none, got {self.flip!r}")

    def transform_observation(
        self, observation: Mapping[str, Any], context: ProfileContext
    ) -> dict[str, Any]:
        obs = dict(observation)
        if self.flip != "none":
            for key, value in obs.items():
                if key in self.RAW_IMAGES or (
                    self.flip == "all" and isinstance(value, np.ndarray) and value.ndim == 3
                ):
                    obs[key] = _flip_180(value)
        state_key = context.state_feature
        if state_key and state_key not in obs and all(k in obs for k in self.RAW_STATE):
            with contextlib.suppress(TypeError, ValueError):  # else validation names the missing state
                obs[state_key] = libero_state(*(obs[k] for k in self.RAW_STATE))
        return obs

    def transform_actions(self, actions: np.ndarray, n_executed: int | None = None) -> np.ndarray:
        out = np.array(actions, dtype=np.float32, copy=True)
        out[..., 6] = binarize_sign(out[..., 6])
        return out


def libero_state(eef_pos: Any, eef_quat_xyzw: Any, gripper_qpos: Any) -> np.ndarray:
    """openpi's LIBERO state: ``[eef_pos, quat2axisangle(eef_quat), gripper_qpos]`` (8-D float32)."""
    pos, quat, grip = (
        np.asarray(v, dtype=np.float64).reshape(-1) for v in (eef_pos, eef_quat_xyzw, gripper_qpos)
    )
    if pos.shape != (3,) or quat.shape != (4,) or grip.shape != (2,):
        raise ValueError("LIBERO state needs eef_pos (3), eef_quat (4) and gripper_qpos (2)")
    return np.concatenate([pos, quat_xyzw_to_axis_angle(quat), grip]).astype(np.float32)


@dataclass
class SimplerEnvProfile(Profile):
    robot: str = "widowx"  # widowx | google
    rotation: str = "euler"  # euler | axis_angle
    sticky_repeat: int = 15
    gripper_command: str = "difference"  # difference | absolute (google only)
    gripper: str = "controller"  # controller | raw (the harness converts it, e.g. vla-eval's gripper_mode)
    _sticky: dict[int, StickyGripper] = field(default_factory=dict, init=False, repr=False)

    PRIMARY_KEYS = ("primary", "image", "rgb")

    def __post_init__(self) -> None:
        self.name, self.action_dim = f"simplerenv-{self.robot}", 7
        if self.robot not in ("widowx", "google"):
            raise ValueError(f"simplerenv: robot must be widowx or google, got {self.robot!r}")
        if self.rotation not in ("euler", "axis_angle"):
            raise ValueError(f"{self.name}: rotation must be euler or axis_angle, got {self.rotation!r}")
        if self.gripper_command not in ("difference", "absolute"):
            raise ValueError(
                f"{self.name}: gripper_command must be difference or absolute, got {self.gripper_command!r}"
            )
        if self.gripper not in ("controller", "raw"):
            raise ValueError(f"{self.name}: gripper must be controller or raw, got {self.gripper!r}")
        self.sticky_repeat = int(self.sticky_repeat)
        if self.sticky_repeat < 1:
            raise ValueError(f"{self.name}: sticky_repeat must be >= 1, got {self.sticky_repeat}")

    def transform_observation(
        self, observation: Mapping[str, Any], context: ProfileContext
    ) -> dict[str, Any]:
        obs = dict(observation)
        images = obs.get("images")
        if context.camera_keys and context.camera_keys[0] not in obs:
            primary = None
            if isinstance(images, Mapping) and images:
                primary = images.get("primary", next(iter(images.values())))
            else:
                key = next(
                    (k for k in self.PRIMARY_KEYS if k in obs and k not in context.mapped_senders), None
                )
                primary = obs.get(key) if key else None
            if primary is not None:
                obs[context.camera_keys[0]] = primary
        state_key = context.state_feature
        if state_key and state_key not in obs:
            agent = obs.get("agent")
            for candidate in ("states", "state"):
                if candidate in obs and candidate not in context.mapped_senders:
                    obs[state_key] = obs[candidate]
                    break
            else:
                if isinstance(agent, Mapping) and "eef_pos" in agent:
                    obs[state_key] = agent["eef_pos"]
        return obs

    def transform_actions(self, actions: np.ndarray, n_executed: int | None = None) -> np.ndarray:
        out = np.array(actions, dtype=np.float32, copy=True)
        if self.rotation == "euler":
            flat = out.reshape(-1, out.shape[-1])
            flat[:, 3:6] = (
                np.stack([euler_to_axis_angle(*row[3:6]) for row in flat]) if len(flat) else flat[:, 3:6]
            )
            out = flat.reshape(out.shape)
        if self.gripper == "raw":
            return out
        if self.robot == "widowx":
            out[..., 6] = binarize_open(out[..., 6])
            return out
        batch, steps = out.shape[0], out.shape[1]
        n_executed = steps if n_executed is None else max(0, min(int(n_executed), steps))
        for row in range(batch):
            state = self._sticky.setdefault(row, StickyGripper(self.sticky_repeat, self.gripper_command))
            for t in range(steps):
                if t == n_executed:  # the rest of the chunk is not executed: do not commit it
                    state = state.copy()
                out[row, t, 6] = state.step(float(out[row, t, 6]))
        return out

    def reset(self) -> None:
        self._sticky.clear()


PROFILES: dict[str, tuple[type[Profile], dict[str, Any]]] = {
    "libero": (LiberoProfile, {}),
    "simplerenv-widowx": (SimplerEnvProfile, {"robot": "widowx"}),
    "simplerenv-google": (SimplerEnvProfile, {"robot": "google"}),
}


def profile_names() -> list[str]:
    return list(PROFILES)


def parse_profile_options(items: Sequence[str] | None) -> dict[str, str]:
    """``["rotation=axis_angle", "flip=none"]`` -> ``{"rotation": "axis_angle", "flip": "none"}``."""
    options: dict[str, str] = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--profile-option takes KEY=VALUE, got {item!r}")
        options[key.strip()] = value.strip()
    return options


def make_profile(name: str | None, options: Mapping[str, Any] | None = None) -> Profile | None:
    """The profile ``name`` with ``options`` (strings are converted to the field's type)."""
    if name is None or name == "none":
        if options:
            raise ValueError("--profile-option needs a --profile")
        return None
    if name not in PROFILES:
        raise ValueError(f"Unknown profile {name!r}; expected one of {', '.join(profile_names())}.")
    cls, fixed = PROFILES[name]
    allowed = {f.name: f for f in fields(cls) if f.init and f.name not in fixed}
    kwargs: dict[str, Any] = dict(fixed)
    for key, value in (options or {}).items():
        if key not in allowed:
            raise ValueError(
                f"--profile {name} has no option {key!r}; its options are {', '.join(allowed) or 'none'}"
            )
        kwargs[key] = int(value) if key == "sticky_repeat" else value
    return cls(**kwargs)
