"""The prior build at scale: the two streaming passes that ``warpavatar prior-build`` makes
(:func:`~warpavatar.prior.build.build_dataset_priors`) against the in-memory build they replaced.

    python -m warpavatar.bench.prior_build [--events N ...] [--reference-max N] [--components K]
        [--kind-components K] [--chart-resolution G] [--seed S] [--out DIR]

Makes N analytic contact events on the procedural head (no simulation: a Gaussian dent along
the smoothed normal at a random vertex of a face region, width 5-20 mm, depth 2-10 mm, zero
beyond three widths; kinds drawn at random among the five), stores them as a prior dataset
(:class:`~warpavatar.prior.dataset.PriorDataset`, sparse float16) and times everything
prior-build computes: the per-vertex PCA, the chart prior, one chart prior per kind and the
held-out curves (per-vertex, per site, chart, per kind; 20 % held out):

* streaming: from the dataset, 256 events decoded at a time, in contact-vertex order, each
  event charted once per pass, :class:`~warpavatar.prior.pca.IncrementalPca` at
  :func:`~warpavatar.prior.pca.streaming_rank`;
* reference (up to ``--reference-max`` events): the dense [N, V, 3] array in memory, exact
  Gram-matrix PCAs and the curve functions of :mod:`warpavatar.prior.pca` /
  :mod:`warpavatar.prior.chart`, each building its own charts, as prior-build did before.

Per row: seconds, peak memory traced by Python (numpy's buffers included), the dataset file's
size, the number of distinct contact vertices (charts to build) and, where both ran, the largest
relative difference of the K leading variances of the pooled priors, their subspace distance
(projector distance / √(2K)) and the largest difference of any held-out curve's relative error.
Writes report.md and results.json into ``--out`` when given.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import tempfile
import time
import tracemalloc

import numpy as np

FACE_REGIONS = ("cheek_left", "cheek_right", "chin", "jaw", "nose", "forehead")


def analytic_events(head, count: int, rng) -> tuple[np.ndarray, dict]:
    """``count`` Gaussian dents [N, V, 3] float32 m on the rest head and their meta fields."""
    from ..prior.scenarios import SCENARIO_KINDS
    from ..sims.head_tissue import smoothed_vertex_normals

    v = head.v_template.numpy().astype(np.float64)
    normals = smoothed_vertex_normals(v, head.faces.numpy())
    names = [r for r in FACE_REGIONS if r in head.regions]
    region_of = np.concatenate([[r] * len(head.regions[r]) for r in names])
    pool = np.concatenate([head.regions[r].numpy() for r in names])
    pick = rng.integers(len(pool), size=count)
    centres = pool[pick]
    out = np.zeros((count, len(v), 3), dtype=np.float32)
    for i, c in enumerate(centres):
        width, depth = rng.uniform(0.005, 0.02), rng.uniform(0.002, 0.01)
        r = np.linalg.norm(v - v[c], axis=1)
        out[i] = -normals * (depth * np.exp(-0.5 * (r / width) ** 2) * (r < 3 * width))[:, None]
    meta = {"kind": np.array(SCENARIO_KINDS)[rng.integers(len(SCENARIO_KINDS), size=count)], "region": region_of[pick],
            "target_vertex": centres.astype(np.int32), "contact_vertex": centres.astype(np.int32)}
    return out, meta


def in_memory_build(ds, surface, test, *, components: int, kind_components: int, ks, **chart_kw) -> dict:
    """What prior-build computed before the streaming build, from the dense array."""
    from ..prior.chart import build_chart_prior, chart_reconstruction_by_kind, chart_reconstruction_curve
    from ..prior.pca import build_pca, event_sites, reconstruction_curve, site_reconstruction_curve

    arr = ds.displacements
    c, kinds = ds.meta["contact_vertex"], ds.meta["kind"]
    sites = event_sites(ds.meta["region"], ds.meta["target_vertex"], surface.vertices)
    out = {"pca": build_pca(arr, components), "chart": build_chart_prior(arr, c, surface, n_components=components, **chart_kw)}
    for k in sorted(set(kinds.tolist())):
        if (kinds == k).sum() >= 2:
            build_chart_prior(arr[kinds == k], c[kinds == k], surface, n_components=kind_components, **chart_kw)
    tr, te = arr[~test], arr[test]
    out["curves"] = [reconstruction_curve(tr, te, ks), site_reconstruction_curve(tr, sites[~test], te, sites[test], ks),
                     chart_reconstruction_curve(tr, c[~test], te, c[test], surface, components=ks, **chart_kw)]
    by_kind = chart_reconstruction_by_kind(tr, c[~test], kinds[~test], te, c[test], kinds[test], surface, components=ks, **chart_kw)
    out["curves"] += [by_kind["kinds"][k] for k in sorted(by_kind["kinds"])] + [by_kind["pooled"]]
    return out


def _traced(fn):
    tracemalloc.start()
    t0 = time.perf_counter()
    result = fn()
    seconds = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return result, seconds, peak / 2**20


def _agreement(a, b, k: int) -> tuple[float, float]:
    k = min(k, a.n_components, b.n_components)
    var = float(np.max(np.abs(a.explained_variance[:k] / b.explained_variance[:k] - 1.0)))
    pa = a.basis[:k].reshape(k, -1).astype(np.float64)
    pb = b.basis[:k].reshape(k, -1).astype(np.float64)
    # ‖PaᵀPa − PbᵀPb‖_F from k × k products (the 3V × 3V projectors are too large at scale)
    cross = pa @ pb.T
    dist2 = max(2.0 * k - 2.0 * float((cross**2).sum()), 0.0)
    return var, float(np.sqrt(dist2) / np.sqrt(2.0 * k))


def run(event_counts, *, reference_max: int, components: int, kind_components: int, chart_radius: float, chart_resolution: int,
        seed: int, log=print) -> list[dict]:
    from ..models.procedural_head import build_procedural_head
    from ..prior.build import build_dataset_priors
    from ..prior.chart import ChartSurface
    from ..prior.dataset import PriorDataset, load_dataset

    head = build_procedural_head()
    chart_kw = dict(radius=chart_radius, resolution=chart_resolution)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in event_counts:
            dense, meta = analytic_events(head, n, np.random.default_rng([seed, n]))
            path = pathlib.Path(tmp) / f"events_{n}.npz"
            PriorDataset.from_dense(dense, meta).save_dataset(path)
            del dense
            ds = load_dataset(path)
            row = {"events": n, "file_mb": path.stat().st_size / 2**20, "distinct_contacts": int(len(np.unique(ds.meta["contact_vertex"])))}
            surface = ChartSurface(head.v_template.numpy(), head.faces.numpy())  # a cold chart cache for each build
            built, row["stream_s"], row["stream_peak_mb"] = _traced(lambda: build_dataset_priors(
                ds, surface, components=components, kind_components=kind_components, holdout=0.2, seed=seed,
                progress=lambda *a: None, **chart_kw))
            if n <= reference_max:
                surface = ChartSurface(head.v_template.numpy(), head.faces.numpy())
                ks = [r["components"] for r in built.curve]
                ref, row["ref_s"], row["ref_peak_mb"] = _traced(lambda: in_memory_build(
                    ds, surface, built.test, components=components, kind_components=kind_components, ks=ks, **chart_kw))
                row["pca_variance_diff"], row["pca_subspace_diff"] = _agreement(built.pca, ref["pca"], components)
                row["chart_variance_diff"], row["chart_subspace_diff"] = _agreement(built.chart.pca, ref["chart"].pca, components)
                mine = [built.curve, built.site_curve, built.chart_curve] + [built.by_kind["kinds"][k] for k in sorted(built.by_kind["kinds"])] \
                    + [built.by_kind["pooled"]]
                row["curve_diff"] = float(max(abs(a["relative"] - b["relative"]) for m, r in zip(mine, ref["curves"]) for a, b in zip(m, r)))
            log(f"{n} events: " + ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()))
            rows.append(row)
    return rows


def format_report(rows, *, components: int, chart_resolution: int) -> str:
    def cell(row, key, fmt):
        return fmt.format(row[key]) if key in row else "-"

    lines = [f"K = {components} components, chart {chart_resolution}²; the whole build (priors and held-out curves): seconds "
             "and peak traced memory [MiB], streaming and in-memory reference; diff: streaming vs reference, largest relative "
             "difference of the K leading variances / subspace distance of the pooled priors, largest difference of a curve's "
             "relative error", "",
             "| events | file MiB | contacts | streaming s | reference s | ratio | streaming peak MiB | reference peak MiB | PCA diff | chart diff | curve diff |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ratio = f"{r['ref_s'] / r['stream_s']:.2f}x" if "ref_s" in r else "-"
        lines.append(
            f"| {r['events']} | {r['file_mb']:.2f} | {r['distinct_contacts']} | {r['stream_s']:.1f} | {cell(r, 'ref_s', '{:.1f}')} | {ratio} | "
            f"{r['stream_peak_mb']:.0f} | {cell(r, 'ref_peak_mb', '{:.0f}')} | "
            f"{cell(r, 'pca_variance_diff', '{:.1e}')} / {cell(r, 'pca_subspace_diff', '{:.1e}')} | "
            f"{cell(r, 'chart_variance_diff', '{:.1e}')} / {cell(r, 'chart_subspace_diff', '{:.1e}')} | {cell(r, 'curve_diff', '{:.1e}')} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m warpavatar.bench.prior_build",
                                     description="prior-build's two streaming passes against the in-memory build they replaced, at several dataset sizes.")
    parser.add_argument("--events", nargs="+", type=int, default=[500, 2000], help="dataset sizes (default 500 2000)")
    parser.add_argument("--reference-max", type=int, default=2000, help="largest size the in-memory reference runs at (default 2000)")
    parser.add_argument("--components", type=int, default=50, help="components of both priors (default 50, as prior-build)")
    parser.add_argument("--kind-components", type=int, default=20, help="components of each kind's chart prior (default 20, as prior-build)")
    parser.add_argument("--chart-radius", type=float, default=0.1, help="chart half-width [m] (default 0.1, as prior-build)")
    parser.add_argument("--chart-resolution", type=int, default=81, help="chart grid points per side (default 81, as prior-build)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the analytic events (default 0)")
    parser.add_argument("--out", default=None, help="folder for report.md and results.json")
    args = parser.parse_args(argv)
    if min(args.events) < 2 or args.components < 1 or args.chart_resolution < 2:
        parser.error("--events: each >= 2; --components >= 1; --chart-resolution >= 2")
    rows = run(args.events, reference_max=args.reference_max, components=args.components, kind_components=args.kind_components,
               chart_radius=args.chart_radius,
               chart_resolution=args.chart_resolution, seed=args.seed, log=lambda s: print(s, file=sys.stderr, flush=True))
    report = format_report(rows, components=args.components, chart_resolution=args.chart_resolution)
    print(report)
    if args.out:
        from ..fileio import atomic_path, write_json

        out = pathlib.Path(args.out)
        write_json(out / "results.json", {"rows": rows, "args": vars(args)})
        with atomic_path(out / "report.md") as tmp:
            tmp.write_text("# Prior build at scale\n\n" + report + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
