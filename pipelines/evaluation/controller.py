"""The dynamics-consistency guided controller of seed Sec. 4.4 / App. B.3, Algorithm 1.

Called once per control frame with the frame's interaction cloud and robot state, it returns the
action to execute now. Per frame t:

1. ``z^obs_t = E(P_t, S_t)``; ``e^dyn_t = ||z^obs_t - FDM(z^obs_{t-1}, a_{t-1})||_2`` (the equation of
   Sec. 4.4); Normal mode when ``e^dyn_t <= tau_dyn``, else Dream mode.
2. ``z^in_t`` = ``z^obs_t`` (Normal) or ``ẑ_t = FDM(z^in_{t-1}, a_{t-1})`` (Dream: the latent rolled
   forward autoregressively, as Algorithm 1 does).
3. ``ẑ^prox_t = IDM(z^in_t - z^in_{t-1})``; the last T_o values of ``z^in`` and ``ẑ^prox`` are kept.
4. When no planned action is left, the policy (phase head -> p^int -> gate -> 10 DDIM steps)
   plans T_a actions from the histories (receding horizon); the next planned action is returned.
5. Both predictions use the action actually executed (the returned one, or what the caller reports
   with ``executed=`` on the next call).

*Choice:* Algorithm 1 measures e^dyn against the rolled-forward ẑ (from z^in), the equation of
Sec. 4.4 against a one-step prediction from the last observation. With the former, once in Dream
mode the prediction drifts away from every later observation and the controller can never return
to Normal; with the latter the check asks "are consecutive observations consistent with the
dynamics?". This controller checks with the equation and dreams with Algorithm 1's chain (one
batched FDM call when they differ). A frame whose cloud lacks an object (NaN rows: the tracker lost
it) is Dream mode whenever a prediction exists: consecutive object-less latents agree with each
other, so the check alone ended Dream mode inside such occlusions (measured, docs/evaluation.md).

Dream mode can be switched off (``dream=False``: the observation is always used, e^dyn is still
measured — the seed's "w/o closed-loop" ablation). A policy without stage 1 (``no-pretrain``) has
no FDM: it always runs in Normal mode and e^dyn is NaN. All state lives in the instance (two
controllers run side by side); ``reset()`` starts a new episode.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import torch

from pipelines.errors import PdxError
from pipelines.learning.policy import PolicyRunner
from pipelines.learning.stage2 import Stage2Policy

NORMAL, DREAM = "normal", "dream"


@dataclass
class ControllerStep:
    """What one control frame did (times in seconds)."""

    action: np.ndarray  # (A,) robot units
    mode: str  # "normal" or "dream"
    e_dyn: float  # NaN when no prediction existed (first frame, no FDM)
    p_int: float  # p^int of this frame's z^in (NaN for variants without the gate)
    gate: float
    plan: np.ndarray | None  # (T_a, A) the chunk planned this frame, None when none was planned
    attention_obs: float | None = None
    attention_prox: float | None = None
    timings: dict[str, float] = field(default_factory=dict)


class DreamController:
    """Algorithm 1 around a trained policy; ``step(cloud, state)`` once per control frame. It is a
    :class:`~pipelines.learning.policy.Policy`: ``select_action(observation)`` is ``step(...).action``."""

    def __init__(
        self,
        policy: Stage2Policy,
        tau_dyn: float,
        dream: bool = True,
        device: str = "cpu",
        seed: int = 0,
        attention: bool = False,
    ) -> None:
        self.runner = PolicyRunner(policy, device, seed)
        self.policy = self.runner.policy
        self.device = self.runner.device
        self.tau_dyn, self.dream, self.attention, self.seed = float(tau_dyn), dream, attention, seed
        self.stage1 = self.policy.stage1
        self.has_fdm = self.policy.has_fdm  # no e^dyn from an untrained FDM (w/o FDM)
        self.reset()

    def reset(self, episode: int | None = None) -> None:
        """Start a new episode: histories, plan, prediction and mode forgotten, the noise generator reseeded.

        Without ``episode`` it is reseeded with the controller's seed (the same observations give the same
        actions in every episode); with it, from the seed and ``episode`` together, so that the episodes of
        an evaluation draw independent noise while an episode run again draws the same."""
        seed = self.seed if episode is None else int(np.random.SeedSequence([self.seed, episode]).generate_state(1)[0])
        self.runner.generator.manual_seed(seed)
        self.mode = NORMAL
        self._z_in: list[torch.Tensor] = []
        self._z_prox: list[torch.Tensor] = []
        self._states: list[torch.Tensor] = []
        self._geometry: list[torch.Tensor] = []
        self._plan: list[np.ndarray] = []
        self._predicted: torch.Tensor | None = None
        self._last_action: np.ndarray | None = None
        self._last_z_in: torch.Tensor | None = None
        self._last_z_obs: torch.Tensor | None = None
        self._att: tuple[float | None, float | None] = (None, None)

    def select_action(self, observation: Mapping[str, np.ndarray]) -> np.ndarray:
        """The action (A,) to execute now for an observation (``point_cloud`` (N, 3) m, ``state`` (S,) rad)."""
        return self.step(observation["point_cloud"], observation["state"]).action

    def predict_action_chunk(self, history: Mapping[str, np.ndarray]) -> np.ndarray:
        """The T_a actions (T_a, A) Algorithm 1 plans after the frames of ``history`` (``point_cloud`` (T, N, 3),
        ``state`` (T, S), optionally ``action`` (T, A): the actions executed after each frame, else the
        controller's own). Starts a new episode: the frames run through the latent path and the mode
        switching as in the loop, and the chunk is planned at the last frame."""
        self.reset()
        actions = history.get("action")
        out = None
        for t, (cloud, state) in enumerate(zip(history["point_cloud"], history["state"], strict=True)):
            self._plan = []  # plan at every frame: the chunk of the last one is returned
            out = self.step(cloud, state, None if actions is None or t == 0 else actions[t - 1])
        if out is None:
            raise PdxError("predict_action_chunk: the history holds no frame")
        return np.asarray(out.plan)

    def _history(self, items: list[torch.Tensor]) -> torch.Tensor:
        n = self.runner.obs_horizon
        padded = [items[0]] * (n - len(items)) + items[-n:]
        return torch.stack(padded)[None]

    @torch.inference_mode()
    def _fdm(self, z: torch.Tensor, action: np.ndarray) -> torch.Tensor:
        """One-step FDM predictions (B, D) from latents (B, D) under the same executed action."""
        fdm = self.stage1.fdm
        a = self.stage1.normalizer.normalize("action", torch.as_tensor(action, dtype=torch.float32, device=self.device))
        actions = torch.zeros(len(z), fdm.horizon, a.shape[-1], device=self.device)
        actions[:, 0] = a
        return fdm.predict(z, actions, torch.ones(len(z), dtype=torch.long, device=self.device))

    @torch.inference_mode()
    def step(self, cloud: np.ndarray, state: np.ndarray, executed: np.ndarray | None = None) -> ControllerStep:
        """One control frame: ``cloud`` (N, 3) metres in the robot base frame (NaN rows: untracked object
        points), ``state`` (S,) radians; ``executed``: the action actually executed since the last call
        (default: the one returned then). Returns the action to execute now."""
        t = {}
        t0 = time.perf_counter()
        if executed is not None:
            self._last_action = np.asarray(executed, dtype=np.float32)
        check = None
        if self.has_fdm and self._last_z_in is not None and self._last_action is not None:
            t1 = time.perf_counter()
            if self.mode == DREAM:
                check, self._predicted = self._fdm(
                    torch.stack([self._last_z_obs, self._last_z_in]), self._last_action
                ).unbind()
            else:
                check = self._predicted = self._fdm(self._last_z_obs[None], self._last_action)[0]
            t["fdm"] = time.perf_counter() - t1
        t1 = time.perf_counter()
        c = torch.as_tensor(np.asarray(cloud, dtype=np.float32), device=self.device)[None]
        s = torch.as_tensor(np.asarray(state, dtype=np.float32), device=self.device)[None]
        z_obs = self.policy.encode(c, s)[0]
        t["encoder"] = time.perf_counter() - t1
        e_dyn = float("nan")
        if check is not None:
            e_dyn = float(torch.linalg.vector_norm(z_obs - check))
            # an object that is not seen (NaN rows: the tracker lost it) is an occlusion whatever e_dyn says:
            # consecutive object-less latents agree with each other, so the check alone would end Dream mode
            unseen = bool(torch.isnan(c).any())
            self.mode = DREAM if (self.dream and (e_dyn > self.tau_dyn or unseen)) else NORMAL
        z_in = self._predicted if self.mode == DREAM else z_obs
        if self.policy.variant.proximity:
            t1 = time.perf_counter()
            before = self._last_z_in if self._last_z_in is not None else z_in
            self._z_prox.append(self.policy.proximity_from_idm(z_in, before))
            t["idm"] = time.perf_counter() - t1
        self._z_in.append(z_in)
        self._states.append(s[0])
        geometry = self.policy.observation_geometry(c[0])
        if geometry is not None:
            self._geometry.append(geometry)
        n = self.runner.obs_horizon
        self._z_in, self._z_prox, self._states = self._z_in[-n:], self._z_prox[-n:], self._states[-n:]
        self._geometry = self._geometry[-n:]
        plan = None
        if not self._plan:
            t1 = time.perf_counter()
            z_prox = (
                self.policy.with_future_proximity(self._history(self._z_prox), z_in[None]) if self._z_prox else None
            )
            out = self.runner.act(
                self._history(self._z_in),
                z_prox,
                self.attention,
                self._history(self._states),
                self._history(self._geometry) if self._geometry else None,
            )
            t["policy"] = time.perf_counter() - t1
            plan = out.actions
            self._plan = list(out.actions)
            self._att = (out.attention_obs, out.attention_prox)
        p_int = gate = float("nan")
        if self.policy.variant.gate:
            t1 = time.perf_counter()
            p, g = self.policy.interaction_gate(z_in)
            p_int, gate = float(p), float(g)
            t["phase"] = time.perf_counter() - t1
        action = self._plan.pop(0)
        self._last_action, self._last_z_in, self._last_z_obs = action, z_in, z_obs
        t["step"] = time.perf_counter() - t0
        return ControllerStep(action, self.mode, e_dyn, p_int, gate, plan, *self._att, timings=t)
