"""The inference API of a trained policy: observation history in, T_a actions in robot units out.

:class:`Policy` is the one interface every runner of a policy offers (``PolicyRunner`` here, the
Algorithm-1 ``DreamController`` of evaluation): ``reset()`` starts an episode, ``select_action(observation)``
returns the action to execute now (receding horizon: a chunk is planned when the last one is used up),
``predict_action_chunk(history)`` the T_a actions after an observation history.

``PolicyRunner.predict_action_chunk(history)`` is stateless: ``history`` holds the last T_o frames (``point_cloud``
(T_o, N, 3) in metres, robot base frame, NaN rows for untracked object points, and ``state`` (T_o, S)
in radians), optionally one frame more at the front, used only for the first IDM difference (without
it the first difference is zero). ``predict_detailed`` also returns p^int, the gate and the share of
cross-attention on observation vs proximity tokens. Conditioning is computed once per call; the 10
denoising steps reuse it. Each runner owns its noise generator (no global state).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from pipelines.errors import PdxError
from pipelines.learning.model_io import load_policy
from pipelines.learning.stage2 import Stage2Policy


class Policy(Protocol):
    """A trained policy as its callers see it. Observations are mappings with ``point_cloud`` (N, 3) metres,
    robot base frame (NaN rows: untracked object points; a ``dp3`` policy reads ``scene_cloud`` instead) and
    ``state`` (S,) radians; a history stacks them over frames (T, N, 3) / (T, S). Actions are in robot units."""

    def reset(self) -> None: ...

    def select_action(self, observation: Mapping[str, np.ndarray]) -> np.ndarray: ...  # (A,)

    def predict_action_chunk(self, history: Mapping[str, np.ndarray]) -> np.ndarray: ...  # (T_a, A)


@dataclass
class PolicyOutput:
    actions: np.ndarray  # (T_a, A) robot units
    sequence: np.ndarray  # (T, A) the whole denoised sequence, robot units
    p_int: np.ndarray | None  # (T_o,) interaction probability per observation frame
    gate: np.ndarray | None  # (T_o,) g(p^int)
    attention_obs: float | None  # share of cross-attention on observation tokens (transformer)
    attention_prox: float | None  # share on proximity tokens


class PolicyRunner:
    """A loaded policy ready for batch-1 inference on ``device``."""

    def __init__(self, policy: Stage2Policy, device: str | torch.device = "cpu", seed: int = 0) -> None:
        self.policy = policy.to(device).eval()
        self.device = torch.device(device)
        self.seed = seed
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        self.reset()

    def reset(self) -> None:
        """A new episode: the frames kept by ``select_action`` and its planned actions are dropped, the noise
        generator is reseeded."""
        self.generator.manual_seed(self.seed)
        self._frames: list[Mapping[str, np.ndarray]] = []
        self._queue: list[np.ndarray] = []

    def select_action(self, observation: Mapping[str, np.ndarray]) -> np.ndarray:
        """The action (A,) to execute now: the next of the chunk planned from the last T_o + 1 observations
        (the first frame repeated at an episode's start); a new chunk when the last is used up."""
        self._frames = [*self._frames, observation][-(self.obs_horizon + 1) :]
        if not self._queue:
            frames = [self._frames[0]] * (self.obs_horizon + 1 - len(self._frames)) + self._frames
            history = {k: np.stack([np.asarray(f[k]) for f in frames]) for k in (self.cloud_key, "state")}
            self._queue = list(self.predict_action_chunk(history))
        return self._queue.pop(0)

    @classmethod
    def load(cls, path: Path | str, device: str = "cpu", seed: int = 0, use_ema: bool = True) -> PolicyRunner:
        return cls(load_policy(path, device, use_ema), device, seed)

    @property
    def obs_horizon(self) -> int:
        return self.policy.cfg.policy.obs_horizon

    @property
    def cloud_key(self) -> str:
        """The observation's cloud: ``point_cloud`` (the interaction cloud), or ``scene_cloud`` (dp3, or a policy
        on a stage 1 of the scene cloud: a depth camera's, (N, 3) metres, base frame)."""
        return self.policy.cloud

    def _check(self, history: Mapping[str, np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
        for key in (self.cloud_key, "state"):
            if key not in history:
                raise PdxError(f"observation history lacks '{key}'")
        cloud = torch.as_tensor(np.asarray(history[self.cloud_key], dtype=np.float32), device=self.device)
        state = torch.as_tensor(np.asarray(history["state"], dtype=np.float32), device=self.device)
        n = self.obs_horizon
        if len(cloud) not in (n, n + 1) or len(state) != len(cloud):
            raise PdxError(
                f"observation history must hold {n} (or {n + 1}) frames of {self.cloud_key} and state, got "
                f"{len(cloud)} and {len(state)}"
            )
        return cloud, state

    @torch.inference_mode()
    def latent_conditions(self, cloud: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """z^obs (1, T_o, D) and the IDM's z^prox (1, L, P) (None without proximity) of raw frames: the
        observation frames' and, with ``policy.future_proximity``, the FDM-predicted frames after them."""
        z = self.policy.encode(cloud.to(self.device, torch.float32), state.to(self.device, torch.float32))
        n = self.obs_horizon
        before = torch.cat([z[:1], z[:-1]]) if len(z) == n else z[:-1]
        z = z[-n:]
        if not self.policy.variant.proximity:
            return z[None], None
        z_prox = self.policy.with_future_proximity(self.policy.proximity_from_idm(z, before)[None], z[-1:])
        return z[None], z_prox

    @torch.inference_mode()
    def act(
        self,
        z_obs: torch.Tensor,
        z_prox: torch.Tensor | None,
        attention: bool = False,
        state: torch.Tensor | None = None,
        geometry: torch.Tensor | None = None,
    ) -> PolicyOutput:
        """Actions from latent conditions (1, T_o, D) / (1, T_o, P), the states (1, T_o, S) and the cloud
        geometry (1, T_o, G) (used by policies conditioned on them): the step Algorithm 1 takes; the initial
        noise is drawn from the runner's generator."""
        return self.act_batch(z_obs, z_prox, [self.generator], attention, state, geometry)[0]

    @torch.inference_mode()
    def act_batch(
        self,
        z_obs: torch.Tensor,
        z_prox: torch.Tensor | None,
        generators: list[torch.Generator],
        attention: bool = False,
        state: torch.Tensor | None = None,
        geometry: torch.Tensor | None = None,
    ) -> list[PolicyOutput]:
        """``act`` for B episodes at once (conditions (B, T_o, ...)), one denoising pass: episode b's initial
        noise is drawn from ``generators[b]`` alone, so its actions are those of a batch-1 call with that
        generator (up to floating-point summation order)."""
        c = self.policy.condition(z_obs, z_prox, state, geometry)
        noise = torch.cat([self.policy.initial_noise(g) for g in generators])
        x, weights = self.policy.sample(c, noise=noise, want_weights=attention)
        n = self.obs_horizon
        actions, seq = self.policy.executed(x).cpu().numpy(), self.policy.to_robot(x).cpu().numpy()
        out = []
        for b in range(len(generators)):
            share_obs = share_prox = None
            if weights is not None:
                mass = weights[b].sum(dim=0)  # (M,) summed over action steps
                total = float(mass.sum())
                share_obs = float(mass[:n].sum()) / total
                share_prox = float(mass[n:].sum()) / total if mass.shape[0] > n else 0.0
            out.append(
                PolicyOutput(
                    actions=actions[b],
                    sequence=seq[b],
                    p_int=c.p_int[b].cpu().numpy() if c.p_int is not None else None,
                    gate=c.gate[b].cpu().numpy() if c.gate is not None else None,
                    attention_obs=share_obs,
                    attention_prox=share_prox,
                )
            )
        return out

    def predict_detailed(self, history: Mapping[str, np.ndarray], attention: bool = False) -> PolicyOutput:
        cloud, state = self._check(history)
        n = self.obs_horizon
        geometry = self.policy.observation_geometry(cloud[-n:])
        return self.act(
            *self.latent_conditions(cloud, state),
            attention=attention,
            state=state[-n:][None],
            geometry=geometry[None] if geometry is not None else None,
        )

    def predict_action_chunk(self, history: Mapping[str, np.ndarray]) -> np.ndarray:
        """The T_a actions (T_a, A) to execute next, in robot units."""
        return self.predict_detailed(history).actions
