"""The two warm starts of a fit, run before its first step: the canonical SDF fitted to the
canonical head-model template (:func:`warm_start_geometry`), and the expression / pose blend
shapes and skinning weights fitted to the head model's (:func:`warm_start_blendshapes`)."""

from __future__ import annotations

import time

import torch

from .frames import FrameData, canonical_template

__all__ = ["warm_start_geometry", "warm_start_blendshapes"]


def warm_start_geometry(avatar, data: "FrameData", *, steps: int, samples: int = 1024, jitter: float = 0.01, seed: int = 0) -> dict:
    """Fit the canonical geometry network's SDF to the signed distance of the canonical template
    (:func:`canonical_template`; Warp mesh SDF, winding-number sign) before the fit: ``steps``
    Adam steps (the avatar's learning rate) of mean |f(u) − sdf(x)/ρ| over ``samples`` points per
    step, half on the template's surface offset by N(0, ``jitter``²) per axis, half uniform in the
    normalisation ball. Only the geometry network moves. Seeded by ``seed`` with its own
    generator, so the fit's random draws are unchanged.

    Returns {"steps", "template_abs_sdf_mm" (mean |f| [mm] at the template's vertices after the
    warm start: 0 where its zero level set passes through them), "seconds"}."""
    from ..ops.mesh_sdf import MeshSequence, mesh_sdf
    from ..ops.sampling import interpolate_surface, sample_surface

    head = avatar.head_model
    dev = avatar.center.device
    canon = canonical_template(head, data, dev)
    faces = head.faces.to(dev).long()
    meshes = MeshSequence(canon, faces)
    rho = float(avatar.norm_radius)
    net = avatar.geometry
    opt = torch.optim.Adam(net.parameters(), lr=avatar.config.learning_rate)
    gen = torch.Generator(device="cpu")
    gen.manual_seed(int(seed) + 104729)
    near = samples // 2
    canon_host, faces_host = canon.cpu(), faces.cpu()  # the draws use the host generator
    t0 = time.perf_counter()
    for _ in range(int(steps)):
        with torch.no_grad():
            face_ids, bary = sample_surface(canon_host, faces_host, near, generator=gen)
            p = interpolate_surface(canon, faces, face_ids.to(dev), bary.to(dev))
            p = p + (torch.randn((near, 3), generator=gen) * jitter).to(dev)
            # uniform in the unit ball: a direction times radius r = U^(1/3)
            d = torch.nn.functional.normalize(torch.randn((samples - near, 3), generator=gen), dim=-1)
            u = d * torch.rand((samples - near, 1), generator=gen) ** (1.0 / 3.0)
            pts = torch.cat([p, avatar.center + u.to(dev) * rho])
            target = mesh_sdf(pts, canon, faces, meshes=meshes).sdf / rho
        loss = (net.sdf(avatar.normalise(pts)) - target).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    with torch.no_grad():
        at_template = float(net.sdf(avatar.normalise(canon)).abs().mean()) * rho
    return {"steps": int(steps), "template_abs_sdf_mm": 1000.0 * at_template, "seconds": time.perf_counter() - t0}


def warm_start_blendshapes(avatar, data: "FrameData", *, steps: int, samples: int = 256, seed: int = 0) -> dict:
    """Fit the contact blend-shape network N to the avatar's prior basis (the λ_n target of
    L_lbs) before the fit: ``steps`` Adam steps (the avatar's learning rate) of mean squared
    N − basis at the canonical head vertices (template + the fit's shape blend), ``samples``
    vertices per step, half drawn from the basis's support (the chart / site vertices), half
    from all vertices, each step with one random frame's latent. Only N's network moves (latents and
    φ stay at their initialisation). Seeded by ``seed`` with its own generator, so the fit's
    random draws are unchanged.

    Returns {"steps", "relative_error" (RMS of N − basis over all vertices / RMS of the basis),
    "relative_error_peak" (the same on the vertices where |basis| exceeds half its maximum),
    "seconds"}."""
    head = avatar.head_model
    dev = avatar.prior_basis.device
    T = data.frame_count
    with torch.no_grad():
        u = avatar.normalise(canonical_template(head, data, dev))
    target = avatar.prior_basis.permute(1, 0, 2)  # [V, k, 3]
    norm = target.norm(dim=-1).amax(-1)  # [V]
    support = torch.nonzero(norm > 0).reshape(-1).cpu()
    V = u.shape[0]
    net = avatar.contact.blendshape_net
    opt = torch.optim.Adam(net.parameters(), lr=avatar.config.learning_rate)
    gen = torch.Generator(device="cpu")
    gen.manual_seed(int(seed) + 7919)
    frames = torch.arange(T, device=dev)
    t0 = time.perf_counter()
    half = samples // 2 if len(support) else 0
    for _ in range(int(steps)):
        ids = torch.cat([support[torch.randint(len(support), (half,), generator=gen)] if half else torch.zeros(0, dtype=torch.long),
                         torch.randint(V, (samples - half,), generator=gen)]).to(dev)
        f = torch.randint(T, (1,), generator=gen).to(dev)
        pred = avatar.contact.blendshapes(u[ids][None], f)
        loss = ((pred - target[ids][None]) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    with torch.no_grad():
        err = torch.zeros(V, device=dev)
        for t in range(T):
            err += ((avatar.contact.blendshapes(u[None], frames[t : t + 1])[0] - target) ** 2).sum((-1, -2)) / T
        ref = (target**2).sum((-1, -2))
        peak = norm > 0.5 * norm.max()
        rel = float(err.mean().sqrt() / ref.mean().sqrt().clamp_min(1e-20))
        rel_peak = float(err[peak].mean().sqrt() / ref[peak].mean().sqrt().clamp_min(1e-20))
    return {"steps": int(steps), "relative_error": rel, "relative_error_peak": rel_peak, "seconds": time.perf_counter() - t0}
