"""An index finger pokes the procedural head's cheek; the two shipped priors try to explain the dent.

    python examples/example_chart_prior.py --device cpu --components 20

Simulates one press with the validation API (``warpavatar.prior.dataset.simulate_deformation``), finds
the contact vertex of the hand, places the shipped chart prior there
(``ChartPrior.at_vertex``) and projects the simulated dent onto its leading components, and
onto as many components of the shipped per-vertex PCA. Prints both relative RMS errors and
writes a picture: simulated | chart prior | per-vertex PCA, |displacement| on one colour scale.
"""

import argparse
import pathlib

import numpy as np
import torch


class Example:
    def __init__(self, *, device: str, components: int, seed: int, depth_mm: float):
        from warpavatar.prior.chart import ChartSurface, contact_vertex, load_default_chart_prior
        from warpavatar.models.procedural_hand import build_procedural_hand
        from warpavatar.models.procedural_head import build_procedural_head
        from warpavatar.prior.pca import load_default_prior
        from warpavatar.prior.scenarios import HeadSurface, sample_scenario, scenario_hand_frames

        self.head = build_procedural_head()
        hand = build_procedural_hand()
        surf = HeadSurface.from_model(self.head)
        params = sample_scenario("index_poke", surf, hand, np.random.default_rng(seed), region="cheek_left")
        params.depth = depth_mm * 1e-3
        self.frames = scenario_hand_frames(params, surf, hand)
        self.hand_faces = hand.faces.numpy()
        self.surf = surf
        self.device = device
        self.centre = contact_vertex(surf.vertices, surf.faces, self.frames[-1])
        self.chart = load_default_chart_prior().at_vertex(ChartSurface(surf.vertices, surf.faces), self.centre, components)
        self.flat = load_default_prior().truncated(components)
        self.fields = {}

    def step(self):
        from warpavatar.prior.dataset import simulate_deformation
        from warpavatar.prior.pca import deformation_error

        sim = simulate_deformation(self.surf.vertices, self.surf.faces, self.surf.regions, self.frames, self.hand_faces,
                                   device=self.device)[-1]
        self.fields = {"simulated": sim}
        for name, prior in (("chart prior", self.chart), ("per-vertex PCA", self.flat)):
            rec = prior.reconstruct(prior.project(sim))
            self.fields[name] = rec
            err = deformation_error(rec, sim)
            print(f"{name} ({prior.n_components} components): RMS error {err['rms_mm']:.3f} mm = "
                  f"{100 * err['relative']:.1f} % of the dent's RMS {err['sim_rms_mm']:.3f} mm")
        print(f"contact vertex {self.centre}, peak dent {np.linalg.norm(sim, axis=1).max() * 1e3:.2f} mm")

    def render(self, out: pathlib.Path, size: int = 160):
        from warpavatar.fileio import write_png
        from warpavatar.ops.raycast import render
        from warpavatar.viz import orbit_cameras

        v = torch.tensor(self.surf.vertices, dtype=torch.float32)
        f = torch.tensor(self.surf.faces, dtype=torch.long)
        near = np.linalg.norm(self.surf.vertices - self.surf.vertices[self.centre], axis=1) < 0.05
        camera = orbit_cameras(v[torch.from_numpy(near)], yaws_deg=(35.0,), width=size, height=size)[0]  # framed on the cheek
        scale = max(np.linalg.norm(self.fields["simulated"], axis=1).max(), 1e-9)
        panels = []
        for field in self.fields.values():
            heat = np.clip(np.linalg.norm(field, axis=1) / scale, 0.0, 1.0)
            colours = torch.tensor(np.stack([0.3 + 0.7 * heat, 0.3 + 0.2 * heat, 0.8 - 0.6 * heat], -1), dtype=torch.float32)
            result = render([(v, f)], [camera], attributes=[colours])
            panels.append(result.attributes[0].numpy() + (~result.mask[0, ..., None]).float().numpy())
        write_png(out / "chart_prior.png", np.concatenate(panels, axis=1))
        print(f"wrote {out / 'chart_prior.png'} (simulated | chart prior | per-vertex PCA)")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--out", default="runs/examples/chart_prior")
    parser.add_argument("--components", type=int, default=20, help="leading components of each prior (default 20)")
    parser.add_argument("--seed", type=int, default=3, help="seed of the poke's placement and hand pose")
    parser.add_argument("--depth-mm", type=float, default=8.0)
    args = parser.parse_args()
    example = Example(device=args.device, components=args.components, seed=args.seed, depth_mm=args.depth_mm)
    example.step()
    example.render(pathlib.Path(args.out))
