"""The simulated tasks: which Adroit environment, which bodies are tracked objects, how success is scored."""

from __future__ import annotations

import contextlib
import io
import os
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from pipelines.errors import PdxError

INSTALL_HINT = "pip install 'pdx[sim]' (mujoco, gymnasium-robotics)"
SUCCESS_RULES = ("steps", "end")


@dataclass(frozen=True)
class TaskSpec:
    """One task. ``arm_gains``: servo (Kp, Kd) per arm joint (N·m/rad or N/m, per rad/s or m/s)."""

    name: str
    env_id: str
    objects: tuple[str, ...]  # MuJoCo bodies tracked as objects, in episodes' order
    arm_gains: dict[str, tuple[float, float]]  # joints driven by the gravity-compensated PD servo
    success_steps: int = 25  # "steps" rule: goal achieved on more than this many steps
    episode_steps: int = 200  # env steps (100 Hz)
    control_dt: float = 0.01  # s, one env step (the Adroit environments' 100 Hz; SimRobot.dt is the simulator's)
    tau_palm: float = 0.05  # phase threshold suggested for build-dataset (docs/sim.md)
    goals: tuple[str, ...] = ()  # MuJoCo sites (or bodies, see goal_kind) tracked as goal markers, after the objects
    goal_kind: str = "site"  # "site": a marker sphere of the site's radius; "body": the body's collision geoms
    scene_camera: str = "fixed"  # the depth camera of the scene cloud (sim/scene_camera.py), 1 m from the table centre
    # or a camera placed for it: (position, look-at point), base frame, metres; scene_camera then names it
    scene_view: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    # the box (base frame, m) kept of what it sees: above the table top (z = 0), the hand and wrist in, most of the
    # forearm (which reaches in from -y) out
    workspace: tuple[tuple[float, float, float], tuple[float, float, float]] = ((-0.5, -0.4, 0.01), (0.5, 0.5, 0.6))

    @property
    def tracked(self) -> tuple[str, ...]:
        """Every tracked name in episodes' order: the objects, then the goal markers."""
        return self.objects + self.goals

    @property
    def measured(self) -> tuple[bool, ...]:
        """Per tracked name, whether a pose tracker measures it: the objects yes, the goal markers (known) no."""
        return tuple(name in self.objects for name in self.tracked)


# Servo gains: translations Kp 800 / Kd 80; rotations Kp 800 / Kd 10; the last forearm rotation Kp 200
# (stiffer gains there oscillate with the hand's inertia; see docs/sim.md).
_SLIDE, _HINGE, _ROLL = (800.0, 80.0), (800.0, 10.0), (200.0, 10.0)

TASKS: dict[str, TaskSpec] = {
    "relocate": TaskSpec(
        "relocate",
        "AdroitHandRelocate-v1",
        ("Object",),
        {"ARTx": _SLIDE, "ARTy": _SLIDE, "ARTz": _SLIDE, "ARRx": _HINGE, "ARRy": _HINGE, "ARRz": _ROLL},
        goals=("target",),
        # the model's cameras look over the forearm, and the hand hides the ball from them as it reaches for it
        # (fewer than 3 of 512 points on it on 76-100 % of the frames before the grasp); from the front right
        # the ball stays in view (docs/sim.md, "Scene cloud")
        scene_camera="front-right",
        scene_view=((0.6, -0.5, 0.6), (0.0, 0.0, 0.1)),
    ),
    "door": TaskSpec(
        "door",
        "AdroitHandDoor-v1",
        ("door", "latch"),
        {"ARTz": _SLIDE, "ARRx": _HINGE, "ARRy": _HINGE, "ARRz": _ROLL},
        tau_palm=0.01,
    ),
    "hammer": TaskSpec(
        "hammer",
        "AdroitHandHammer-v1",
        ("Object", "nail_board", "nail"),
        {"ARRx": _HINGE, "ARRy": _HINGE},
        # the model's camera loses the hammer under the closing hand (fewer than 3 points within 5 cm of its
        # centre on 70-78 % of the frames of the grasp); from the front left it keeps 13-31 points on it and
        # 65-78 on the nail board (docs/sim.md, "Scene cloud")
        scene_camera="front-left",
        scene_view=((-0.6, -0.5, 0.6), (0.0, 0.0, 0.15)),
    ),
    "pen": TaskSpec(
        "pen",
        "AdroitHandPen-v1",
        ("Object",),
        {},  # no arm: the forearm is fixed, the wrist and fingers are position servos
        goals=("target",),
        goal_kind="body",
        tau_palm=0.01,
    ),
}


def task_spec(name: str) -> TaskSpec:
    """The task called ``name``; a PdxError listing the tasks otherwise."""
    if name not in TASKS:
        raise PdxError(f"unknown task '{name}' (tasks: {', '.join(sorted(TASKS))})")
    return TASKS[name]


def simulator() -> tuple[ModuleType, ModuleType]:
    """(mujoco, gymnasium) with the Adroit environments registered; a PdxError saying how to install."""
    try:
        import gymnasium
        import mujoco

        with contextlib.redirect_stderr(io.StringIO()):  # a notice about the Dense-v1 rewards, not ours to show
            import gymnasium_robotics
    except ImportError as exc:
        raise PdxError(f"the simulator is not installed ({exc.name} is missing): {INSTALL_HINT}") from None
    gymnasium.register_envs(gymnasium_robotics)
    return mujoco, gymnasium


RENDER_PX = 128


def rendering_error(exc: Exception) -> PdxError:
    """The one-line error for a GL back-end that does not work here, naming the MUJOCO_GL tried."""
    message = str(exc).splitlines()[0] if str(exc) else "no message"
    return PdxError(
        f"rendering is unavailable with MUJOCO_GL={os.environ.get('MUJOCO_GL', '(unset)')} "
        f"({type(exc).__name__}: {message}); try MUJOCO_GL=egl or osmesa, or --frames 0"
    )


def gl_backend_problem() -> str | None:
    """Why ``import mujoco`` fails here (it starts the GL back-end named by MUJOCO_GL at import), or None:
    not installed is no problem, a broken back-end is; without MUJOCO_GL there is none to break."""
    if not os.environ.get("MUJOCO_GL"):
        return None
    try:
        import mujoco  # noqa: F401
    except ImportError:
        return None
    except Exception as exc:  # an unknown or unusable MUJOCO_GL: RuntimeError, AttributeError, ...
        return str(rendering_error(exc)).replace(", or --frames 0", ", or unset it")
    return None


def make_env(spec: TaskSpec, render: bool = False) -> Any:
    """A fresh gymnasium environment of the task (offscreen low-resolution RGB rendering when ``render``;
    MUJOCO_GL defaults to egl)."""
    _, gymnasium = simulator()
    kwargs: dict[str, Any] = {"max_episode_steps": spec.episode_steps}
    if not render:
        return gymnasium.make(spec.env_id, **kwargs)
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        env = gymnasium.make(spec.env_id, render_mode="rgb_array", width=RENDER_PX, height=RENDER_PX, **kwargs)
        env.reset(seed=0)
        env.render()
    except Exception as exc:  # the GL back-ends raise many types
        raise rendering_error(exc) from None
    return env
