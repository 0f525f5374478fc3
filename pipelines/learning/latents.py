"""Per-frame stage-1 latents of a dataset, computed once with the frozen stage-1 model.

Stage 2 trains on windows of these instead of re-encoding every cloud every step (the encoder is
frozen and deterministic, so the result is the same). Clouds are read a chunk at a time; the
table holds about (D + P + S + 1) floats per frame.

- ``z_obs`` (T, D): encoder latent of each frame;
- ``z_vae`` (T, P): VAE posterior mean of the frame's measured region proximity (training target);
- ``z_idm`` (T, P): IDM estimate from the latent difference to the episode's previous frame (the
  first frame of an episode uses a zero difference) — the inference path;
- ``z_prox`` (T, P): ``z_vae`` where the frame is valid, ``z_idm`` where the object was not tracked
  (no measured proximity exists there);
- ``valid`` (T,);
- ``state`` (T, S): the frame's robot state, raw (for policies conditioned on it);
- ``geometry`` (T, G): the cloud's part centroids (and with ``shape`` their moments;
  ``cloud_features.cloud_geometry``), raw metres.
"""

from __future__ import annotations

import numpy as np
import torch

from pipelines.learning.cloud_features import cloud_geometry
from pipelines.learning.data import FrameStore
from pipelines.learning.sampler import episode_bounds
from pipelines.learning.stage1 import Stage1Model

# Frames encoded at once: 2,000 frames of 1,536 points, tiny encoder, one CPU thread: 32 a chunk 1.8-2.1 s,
# 256 a chunk 4.9-5.5 s (the per-point activations of 256 frames, 100 MB each, stream through memory).
ENCODE_CHUNK = 32


@torch.no_grad()
def rollout_proximity(stage1: Stage1Model, z: torch.Tensor, steps: int) -> torch.Tensor:
    """Proximity latents (..., steps, P) of the ``steps`` frames after each latent z (..., D): the FDM's
    action-free prediction (all-zero normalised actions, the prior action dropout trains) rolled forward,
    ẑ_0 = z, ẑ_{k+1} = FDM(ẑ_k), and IDM(ẑ_k, ẑ_{k-1}) at each predicted frame."""
    lead = z.shape[:-1]
    prev = z.reshape(-1, z.shape[-1])
    fdm = stage1.fdm
    zero = torch.zeros(len(prev), fdm.horizon, fdm.action.in_features, device=z.device)
    one = torch.ones(len(prev), dtype=torch.long, device=z.device)
    out = []
    for _ in range(steps):
        nxt = fdm.predict(prev, zero, one)
        out.append(stage1.idm(nxt, prev))
        prev = nxt
    if not out:
        return z.new_zeros(*lead, 0, stage1.cfg.vae.latent)
    return torch.stack(out, dim=-2).view(*lead, steps, -1)


@torch.no_grad()
def frame_latents(
    stage1: Stage1Model,
    store: FrameStore,
    episode_ends: np.ndarray,
    device: torch.device,
    chunk: int = ENCODE_CHUNK,
    shape: bool = False,
) -> dict[str, torch.Tensor]:
    """The latent table of every frame (tensors on ``device``), encoded ``chunk`` frames at a time; ``store``
    reads the stage-1 encoder's cloud (``stage1.cfg.cloud``) besides the interaction cloud."""
    total = int(episode_ends[-1]) if len(episode_ends) else 0
    z_obs, z_vae, valid, states, geometry = [], [], [], [], []
    stage1 = stage1.eval()
    for s in range(0, total, chunk):
        f = store.frames(np.arange(s, min(total, s + chunk)))
        cloud = torch.from_numpy(f["point_cloud"].astype(np.float32)).to(device)
        observed = cloud if stage1.cfg.cloud == "point_cloud" else torch.from_numpy(f[stage1.cfg.cloud]).to(device)
        state = torch.from_numpy(f["state"].astype(np.float32)).to(device)
        prox = torch.from_numpy(np.nan_to_num(f["prox"].astype(np.float32))).to(device)
        z_obs.append(stage1.encode(observed.float(), state))
        states.append(state)
        geometry.append(cloud_geometry(cloud, stage1.point_part, shape))
        z_vae.append(stage1.vae.posterior(prox)[0])
        valid.append(torch.from_numpy(f["valid"].astype(bool)).to(device))
    z = torch.cat(z_obs)
    before = z.clone()
    before[1:] = z[:-1]
    for start, _end in episode_bounds(episode_ends):
        if start < total:
            before[start] = z[start]
    z_idm = stage1.idm(z, before)
    vae = torch.cat(z_vae)
    ok = torch.cat(valid)
    return {
        "z_obs": z,
        "z_vae": vae,
        "z_idm": z_idm,
        "z_prox": torch.where(ok[:, None], vae, z_idm),
        "valid": ok,
        "state": torch.cat(states),
        "geometry": torch.cat(geometry),
    }
