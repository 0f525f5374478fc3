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

In Dream mode no input the policy reads comes from the untrusted cloud: z^in is the FDM's, the robot
state is measured (the joints are not occluded), and a ``geometry_condition`` policy's part centroids
are held from the last trusted frame (Normal mode, every point seen) — moving with the hand for a part
that touched it then (within ``CONTACT_RADIUS_M``), fixed in the base frame otherwise; with
``policy.geometry_shape`` the parts' moments held as they were (docs/evaluation.md).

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
from pipelines.learning.cloud_features import held_geometry, part_touches_hand, tracked_parts
from pipelines.learning.latents import ENCODE_CHUNK
from pipelines.learning.policy import PolicyRunner
from pipelines.learning.stage1 import Stage1Model
from pipelines.learning.stage2 import Stage2Policy

NORMAL, DREAM = "normal", "dream"
CONTACT_RADIUS_M = 0.02  # a part this close to a hand point is held, and so moves with the hand in Dream mode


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


@torch.inference_mode()
def one_step_prediction(stage1: Stage1Model, z: torch.Tensor, action: np.ndarray) -> torch.Tensor:
    """The FDM's one-step predictions (B, D) of the next latents from latents ``z`` (B, D) under the executed
    actions (B, A) (raw units): the check of Algorithm 1 and Dream mode's roll-out."""
    fdm = stage1.fdm
    a = stage1.normalizer.normalize("action", torch.as_tensor(action, dtype=torch.float32, device=z.device))
    actions = torch.zeros(len(z), fdm.horizon, a.shape[-1], device=z.device)
    actions[:, 0] = a
    return fdm.predict(z, actions, torch.ones(len(z), dtype=torch.long, device=z.device))


@torch.inference_mode()
def clean_e_dyn(policy: Stage2Policy, clouds: np.ndarray, states: np.ndarray, executed: np.ndarray) -> np.ndarray:
    """e^dyn (L,) of an episode's frames as the controller's check computes it, all frames in one batch:
    ||E(P_t, q_t) - FDM(E(P_{t-1}, q_{t-1}), a_{t-1})||, NaN at frame 0. ``clouds`` (L, N, 3) metres in the
    base frame, ``states`` (L, S) radians, ``executed`` (L, A) the actions executed after each frame."""
    out = np.full(len(clouds), np.nan)
    if len(clouds) < 2:
        return out
    device = policy.gate_state.device
    z = torch.cat(
        [
            policy.encode(
                torch.as_tensor(clouds[s : s + ENCODE_CHUNK], dtype=torch.float32, device=device),
                torch.as_tensor(states[s : s + ENCODE_CHUNK], dtype=torch.float32, device=device),
            )
            for s in range(0, len(clouds), ENCODE_CHUNK)
        ]
    )
    check = one_step_prediction(policy.stage1, z[:-1], np.asarray(executed[:-1]))
    out[1:] = torch.linalg.vector_norm(z[1:] - check, dim=-1).cpu().numpy()
    return out


class DreamController:
    """Algorithm 1 around a trained policy; ``step(cloud, state)`` once per control frame. It is a
    :class:`~pipelines.learning.policy.Policy`: ``select_action(observation)`` is ``step(...).action``.

    ``step_batch`` runs B episodes in lockstep (a batched closed-loop evaluation): one encoder, FDM, IDM and
    policy call per frame for all of them, each episode with its own histories, mode, plan and noise
    generator, so that each gets the actions it would get alone (up to floating-point summation order).
    ``reset(episodes=[...])`` starts B episodes; ``step`` is ``step_batch`` with B = 1."""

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

    def reset(self, episode: int | None = None, episodes: list[int] | None = None) -> None:
        """Start a new episode (or B episodes, ``episodes``): histories, plans, predictions and modes forgotten,
        the noise generators reseeded.

        Without ``episode`` the one generator is reseeded with the controller's seed (the same observations
        give the same actions in every episode); with it, from the seed and ``episode`` together, so that the
        episodes of an evaluation draw independent noise while an episode run again draws the same. Each of
        ``episodes`` gets the generator ``reset(episode=e)`` would give it."""
        keys = [episode] if episodes is None else list(episodes)
        if not keys:
            raise PdxError("reset(episodes=...): no episode")
        self._generators = []
        for key in keys:
            seed = self.seed if key is None else int(np.random.SeedSequence([self.seed, key]).generate_state(1)[0])
            g = self.runner.generator if len(keys) == 1 else torch.Generator(device=self.device)
            self._generators.append(g.manual_seed(seed))
        self.batch = len(keys)
        self._dreaming = np.zeros(self.batch, bool)
        self._z_in: list[torch.Tensor] = []  # per frame (B, D)
        self._z_prox: list[torch.Tensor] = []  # per frame (B, P)
        self._states: list[torch.Tensor] = []  # per frame (B, S)
        self._geometry: list[torch.Tensor] = []  # per frame (B, G)
        self._plan: list[np.ndarray] = []  # per planned frame still to execute (B, A)
        self._predicted: torch.Tensor | None = None
        self._last_action: np.ndarray | None = None  # (B, A)
        self._last_z_in: torch.Tensor | None = None
        self._last_z_obs: torch.Tensor | None = None
        self._att: list[tuple[float | None, float | None]] = [(None, None)] * self.batch
        self._trusted_cloud: torch.Tensor | None = None  # (B, N, 3) each episode's last trusted cloud
        self._has_held = torch.zeros(self.batch, dtype=torch.bool, device=self.device)
        # what Dream mode holds, from the last trusted cloud: its geometry (B, G) and which parts touched the
        # hand (B, O); computed when an episode enters Dream mode, stale once a newer cloud is trusted
        self._held: tuple[torch.Tensor, torch.Tensor] | None = None
        self._held_stale = torch.zeros(self.batch, dtype=torch.bool, device=self.device)

    @property
    def mode(self) -> str:
        """The mode of a batch-1 controller's episode (``NORMAL`` or ``DREAM``)."""
        return DREAM if self._dreaming[0] else NORMAL

    def select_action(self, observation: Mapping[str, np.ndarray]) -> np.ndarray:
        """The action (A,) to execute now for an observation (``point_cloud`` (N, 3) m, or a dp3 policy's
        ``scene_cloud``, and ``state`` (S,) rad)."""
        return self.step(observation[self.runner.cloud_key], observation["state"]).action

    def predict_action_chunk(self, history: Mapping[str, np.ndarray]) -> np.ndarray:
        """The T_a actions (T_a, A) Algorithm 1 plans after the frames of ``history`` (``point_cloud`` (T, N, 3),
        ``state`` (T, S), optionally ``action`` (T, A): the actions executed after each frame, else the
        controller's own). Starts a new episode: the frames run through the latent path and the mode
        switching as in the loop, and the chunk is planned at the last frame."""
        self.reset()
        actions = history.get("action")
        out = None
        for t, (cloud, state) in enumerate(zip(history[self.runner.cloud_key], history["state"], strict=True)):
            self._plan = []  # plan at every frame: the chunk of the last one is returned
            out = self.step(cloud, state, None if actions is None or t == 0 else actions[t - 1])
        if out is None:
            raise PdxError("predict_action_chunk: the history holds no frame")
        return np.asarray(out.plan)

    def _history(self, items: list[torch.Tensor]) -> torch.Tensor:
        """The last T_o frames (B, T_o, ...) of a per-frame history, the first frame repeated before it."""
        n = self.runner.obs_horizon
        padded = [items[0]] * (n - len(items)) + items[-n:]
        return torch.stack(padded, dim=1)

    def _fdm(self, z: torch.Tensor, action: np.ndarray) -> torch.Tensor:
        return one_step_prediction(self.stage1, z, action)

    def _trusted_geometry(self, cloud: torch.Tensor, geometry: torch.Tensor) -> torch.Tensor:
        """This frame's geometry condition (B, G): the observed one (``geometry``, from ``cloud`` (B, N, 3)) in a
        trusted frame (Normal mode, no NaN), whose cloud is remembered; in Dream mode the last trusted cloud's,
        held as :func:`~pipelines.learning.cloud_features.held_geometry` does. An episode with no trusted frame
        yet keeps its observation."""
        dreaming = torch.as_tensor(self._dreaming, device=self.device)
        trusted = ~dreaming & torch.isfinite(geometry).all(dim=-1)
        if self._trusted_cloud is None:
            self._trusted_cloud = torch.full_like(cloud, float("nan"))
        self._trusted_cloud[trusted] = cloud[trusted]
        self._has_held |= trusted
        self._held_stale |= trusted
        hold = dreaming & self._has_held
        if not hold.any():
            return geometry
        new = hold & self._held_stale
        parts = tracked_parts(self.policy.geometry_part)
        if new.any():  # the cloud-wide work once a Dream period, not every dreaming frame
            last = self._trusted_cloud[new]
            if self._held is None:
                self._held = (
                    torch.full_like(geometry, float("nan")),
                    torch.zeros(len(geometry), parts, dtype=torch.bool, device=self.device),
                )
            self._held[0][new] = self.policy.observation_geometry(last)
            self._held[1][new] = part_touches_hand(last, self.policy.geometry_part, CONTACT_RADIUS_M)
            self._held_stale &= ~new
        then, touching = self._held[0][hold], self._held[1][hold]
        centroids = then[:, 3 : 3 + 3 * parts].reshape(len(then), parts, 3)  # relative to the hand's centroid then
        shaped = self.policy.cfg.policy.geometry_shape
        moments = then[:, 3 + 3 * parts :].reshape(len(then), parts, 6) if shaped else None
        out = geometry.clone()
        hand = geometry[hold, :3]
        out[hold] = held_geometry(hand, centroids + then[:, None, :3], centroids, touching, moments)
        return out

    @torch.inference_mode()
    def step(self, cloud: np.ndarray, state: np.ndarray, executed: np.ndarray | None = None) -> ControllerStep:
        """One control frame: ``cloud`` (N, 3) metres in the robot base frame (NaN rows: untracked object
        points), ``state`` (S,) radians; ``executed``: the action actually executed since the last call
        (default: the one returned then). Returns the action to execute now."""
        if self.batch != 1:
            raise PdxError(f"step: this controller runs {self.batch} episodes; use step_batch")
        return self.step_batch(cloud[None], state[None], None if executed is None else np.asarray(executed)[None])[0]

    @torch.inference_mode()
    def step_batch(
        self, clouds: np.ndarray, states: np.ndarray, executed: np.ndarray | None = None
    ) -> list[ControllerStep]:
        """One control frame of each of the B episodes: ``clouds`` (B, N, 3) metres in the robot base frame,
        ``states`` (B, S) radians, ``executed`` (B, A) or None (as in ``step``). The timings are the batch's."""
        t = {}
        t0 = time.perf_counter()
        if len(clouds) != self.batch or len(states) != self.batch:
            raise PdxError(f"step_batch: {len(clouds)} clouds and {len(states)} states for {self.batch} episodes")
        if executed is not None:
            self._last_action = np.asarray(executed, dtype=np.float32)
        check = None
        if self.has_fdm and self._last_z_in is not None and self._last_action is not None:
            t1 = time.perf_counter()
            # the check from the last observation; the dreaming episodes also roll their z^in forward
            rolled = np.flatnonzero(self._dreaming)
            z = torch.cat([self._last_z_obs, self._last_z_in[rolled]])
            pred = self._fdm(z, np.concatenate([self._last_action, self._last_action[rolled]]))
            check, self._predicted = pred[: self.batch], pred[: self.batch].clone()
            self._predicted[rolled] = pred[self.batch :]
            t["fdm"] = time.perf_counter() - t1
        t1 = time.perf_counter()
        c = torch.as_tensor(np.asarray(clouds, dtype=np.float32), device=self.device)
        s = torch.as_tensor(np.asarray(states, dtype=np.float32), device=self.device)
        z_obs = self.policy.encode(c, s)
        t["encoder"] = time.perf_counter() - t1
        e_dyn = np.full(self.batch, np.nan)
        if check is not None:
            e_dyn = torch.linalg.vector_norm(z_obs - check, dim=-1).cpu().numpy().astype(np.float64)
            # an object that is not seen (NaN rows: the tracker lost it) is an occlusion whatever e_dyn says:
            # consecutive object-less latents agree with each other, so the check alone would end Dream mode
            unseen = torch.isnan(c).flatten(1).any(dim=1).cpu().numpy()
            self._dreaming = self.dream & ((e_dyn > self.tau_dyn) | unseen)
        z_in = (
            torch.where(torch.as_tensor(self._dreaming)[:, None], self._predicted, z_obs)
            if check is not None
            else z_obs
        )
        if self.policy.variant.proximity:
            t1 = time.perf_counter()
            before = self._last_z_in if self._last_z_in is not None else z_in
            self._z_prox.append(self.policy.proximity_from_idm(z_in, before))
            t["idm"] = time.perf_counter() - t1
        self._z_in.append(z_in)
        self._states.append(s)
        geometry = self.policy.observation_geometry(c)
        if geometry is not None:
            self._geometry.append(self._trusted_geometry(c, geometry) if self.dream and self.has_fdm else geometry)
        n = self.runner.obs_horizon
        self._z_in, self._z_prox, self._states = self._z_in[-n:], self._z_prox[-n:], self._states[-n:]
        self._geometry = self._geometry[-n:]
        planned = None
        if not self._plan:
            t1 = time.perf_counter()
            z_prox = self.policy.with_future_proximity(self._history(self._z_prox), z_in) if self._z_prox else None
            outs = self.runner.act_batch(
                self._history(self._z_in),
                z_prox,
                self._generators,
                self.attention,
                self._history(self._states),
                self._history(self._geometry) if self._geometry else None,
            )
            t["policy"] = time.perf_counter() - t1
            planned = np.stack([o.actions for o in outs])  # (B, T_a, A)
            self._plan = list(planned.transpose(1, 0, 2))
            self._att = [(o.attention_obs, o.attention_prox) for o in outs]
        p_int = gate = np.full(self.batch, np.nan)
        if self.policy.variant.gate:
            t1 = time.perf_counter()
            p, g = self.policy.interaction_gate(z_in)
            p_int, gate = p.reshape(self.batch).cpu().numpy(), g.reshape(self.batch).cpu().numpy()
            t["phase"] = time.perf_counter() - t1
        action = self._plan.pop(0)
        self._last_action, self._last_z_in, self._last_z_obs = action, z_in, z_obs
        t["step"] = time.perf_counter() - t0
        return [
            ControllerStep(
                action[b],
                DREAM if self._dreaming[b] else NORMAL,
                float(e_dyn[b]),
                float(p_int[b]),
                float(gate[b]),
                None if planned is None else planned[b],
                *self._att[b],
                timings=t,
            )
            for b in range(self.batch)
        ]
