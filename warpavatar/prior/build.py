"""Every prior of a contact dataset and their held-out curves in two streaming passes
(:func:`build_dataset_priors`, what ``warpavatar prior-build`` and ``sim-prior`` run).

A dataset of 20,000 events is 2.1 GB dense and the chart of a contact vertex takes ~0.1 s to
build, so the build reads the events a chunk at a time in contact-vertex order and charts each
event once per pass: the first pass feeds every PCA (all events, per kind, the training share,
per site, each kind's training share, each mixture cluster), the second projects the held-out
events onto the training priors. The in-memory
functions of :mod:`warpavatar.prior.pca` and :mod:`warpavatar.prior.chart`
(``reconstruction_curve`` and its kin) give the same curves for arrays; tests compare the two."""

from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np

from ..errors import UserError
from .chart import ChartPrior, ChartSurface, chart_errors
from .mixture import ChartMixture, cluster_conditions, contact_conditions
from .pca import IncrementalPca, PcaPrior, event_sites, project_errors, streaming_rank

__all__ = ["PRIOR_CURVE_COMPONENTS", "DatasetPriors", "build_dataset_priors"]

# component counts of the held-out curves (those above the training events' rank are left out)
PRIOR_CURVE_COMPONENTS = (5, 10, 20, 30, 50, 100)


@dataclass
class DatasetPriors:
    """The priors of a dataset and their held-out curves.

    ``pca`` the per-vertex PCA of all events; ``chart`` the chart prior of all events;
    ``kind_charts`` {kind: chart prior of that kind's events}; ``test`` bool [N] the held-out
    events (dataset order); ``sites`` str [N] (:func:`~warpavatar.prior.pca.event_sites`);
    ``curve`` / ``site_curve`` / ``chart_curve``: rows {components, used, rms_mm, relative,
    test_rms_mm} (``chart_only`` too for the chart) of the per-vertex PCA, the per-site PCAs and
    the chart prior built from the training events, on the held-out ones ([] when nothing is
    held out); ``by_kind``: {"kinds": {kind: rows}, "pooled": rows, "skipped": [kind]} of a chart
    prior per kind (None with one kind). ``kind_mixtures`` {kind: :class:`ChartMixture` of all
    its events} and ``by_kind_mixture`` {kind: rows} of the mixtures of the training events on
    the held-out ones, each event placed in the component nearest its condition (empty without
    ``kind_mixtures``)."""

    pca: PcaPrior
    chart: ChartPrior
    kind_charts: dict
    test: np.ndarray
    sites: np.ndarray
    curve: list
    site_curve: list
    chart_curve: list
    by_kind: dict | None
    kind_mixtures: dict
    by_kind_mixture: dict


class _Errors:
    """Squared errors of held-out events with the leading k components, per k."""

    def __init__(self, ks):
        self.err2 = np.zeros(len(ks))
        self.ref2 = 0.0
        self.trip2 = 0.0
        self.vectors = 0
        self.used = np.zeros(len(ks), dtype=np.int64)

    def rows(self, components, *, chart: bool = False) -> list[dict]:
        n, ref2 = self.vectors, self.ref2
        rows = []
        for i, k in enumerate(components):
            row = {"components": int(k), "used": int(self.used[i]), "rms_mm": 1000.0 * np.sqrt(self.err2[i] / n) if n else 0.0,
                   "relative": float(np.sqrt(self.err2[i] / ref2)) if ref2 > 0 else 0.0,
                   "test_rms_mm": 1000.0 * np.sqrt(ref2 / n) if n else 0.0}
            if chart:
                row["chart_only"] = float(np.sqrt(self.trip2 / ref2)) if ref2 > 0 else 0.0
            rows.append(row)
        return rows


def build_dataset_priors(ds, surface: ChartSurface, *, components: int, kind_components: int, radius: float, resolution: int,
                         holdout: float, seed: int, source: str = "", kind_mixtures: int = 0, chunk: int = 256,
                         progress=None) -> DatasetPriors:
    """Priors and held-out curves of the dataset ``ds`` (:class:`~warpavatar.prior.dataset.PriorDataset`).

    components / kind_components: of the pooled priors / of each kind's chart prior.
    radius [m], resolution: the chart. holdout: share of events held out for the curves, drawn
    with ``numpy.random.default_rng(seed)`` in the dataset's order (none when fewer than 2
    would remain). source: the priors' note (each kind's adds its kind and count).
    kind_mixtures: M >= 2 also builds a :class:`ChartMixture` of M clusters for each kind with at
    least 2M events (clusters of fewer than 2 events dropped), and its held-out curve.
    progress(stage, done, total) after each chunk (default: a line on stderr)."""
    N = ds.event_count
    if N < 2:
        raise UserError(f"dataset: need at least 2 events, got {N}")
    if "contact_vertex" not in ds.meta or (np.asarray(ds.meta["contact_vertex"]) < 0).any():
        raise UserError("dataset: no contact_vertex per event (a dataset of an older version); regenerate it with sim-prior")
    if ds.vertex_count != len(surface.vertices):
        raise UserError(f"dataset: events of a {ds.vertex_count}-vertex head; the chart surface has {len(surface.vertices)}")
    progress = progress or _stderr_progress
    kinds = np.asarray(ds.meta["kind"]).astype(str)
    centres = np.asarray(ds.meta["contact_vertex"], dtype=np.int64)
    sites = event_sites(ds.meta["region"], ds.meta["target_vertex"], surface.vertices)
    n_test = int(round(holdout * N))
    test = np.zeros(N, dtype=bool)
    if n_test >= 1 and N - n_test >= 2:
        test[np.random.default_rng(seed).choice(N, n_test, replace=False)] = True
    train = ~test
    ks = [k for k in PRIOR_CURVE_COMPONENTS if k <= int(train.sum()) - 1] or [int(train.sum()) - 1]
    G, P, V = int(resolution), int(resolution) ** 2, ds.vertex_count
    kind_names = sorted(set(kinds.tolist()))
    multi_kind = len(kind_names) > 1

    # pass 1: every PCA
    acc = {"pca": IncrementalPca(V, rank=streaming_rank(components)), "chart": IncrementalPca(P, rank=streaming_rank(components))}
    for k in kind_names:
        if (kinds == k).sum() >= 2:
            acc[("kind", k)] = IncrementalPca(P, rank=streaming_rank(kind_components))
    if test.any():
        acc["train_pca"] = IncrementalPca(V, rank=streaming_rank(max(ks)))
        acc["train_chart"] = IncrementalPca(P, rank=streaming_rank(max(ks)))
        for s in np.unique(sites[test]):
            if (train & (sites == s)).sum() >= 2:
                acc[("site", s)] = IncrementalPca(V, rank=streaming_rank(max(ks)))
        if multi_kind:
            for k in kind_names:
                if (train & (kinds == k)).sum() >= 2 and (test & (kinds == k)).any():
                    acc[("train_kind", k)] = IncrementalPca(P, rank=streaming_rank(max(ks)))
    # the mixtures' clusters, from the events' conditions alone (no displacement needed):
    # labels[("mix", kind)] over all of the kind's events, [("train_mix", kind)] over its
    # training share (−1: not in the mixture)
    labels, clusters = {}, {}
    if kind_mixtures >= 2:
        if "depth" not in ds.meta:
            raise UserError("dataset: no depth per event, which the mixtures' conditions need; regenerate it with sim-prior")
        cond = contact_conditions(surface.vertices, centres, ds.meta["depth"])
        for k in kind_names:
            for key, sel in ((("mix", k), kinds == k), (("train_mix", k), train & (kinds == k))):
                if key[0] == "train_mix" and not (test & (kinds == k)).any():
                    continue
                members = np.nonzero(sel)[0]
                if len(members) < 2 * kind_mixtures:
                    continue
                centroids, scale, lab = cluster_conditions(cond[members], kind_mixtures, seed=seed)
                labels[key] = np.full(N, -1, dtype=np.int64)
                labels[key][members] = lab
                clusters[key] = (centroids, scale)
                rank = streaming_rank(kind_components if key[0] == "mix" else max(ks))
                for j in range(kind_mixtures):
                    if (lab == j).sum() >= 2:
                        acc[(*key, j)] = IncrementalPca(P, rank=rank)
    order = np.argsort(centres, kind="stable")  # each contact's chart built once per pass
    done = 0
    for idx, d in ds.chunks(order, size=chunk):
        charts = np.stack([surface.chart(int(c), radius, G).encode(e) for c, e in zip(centres[idx], d)]).reshape(len(idx), P, 3)
        acc["pca"].update(d)
        acc["chart"].update(charts)
        for key, sel in _routes(acc, idx, kinds, sites, train, labels):
            acc[key].update((d if key == "train_pca" or key[0] == "site" else charts)[sel])
        done += len(idx)
        progress("priors", done, N)
    pca = acc["pca"].prior(components, source=source)
    chart = ChartPrior(acc["chart"].prior(components, source=source), float(radius), G)
    kind_charts = {k: ChartPrior(acc[("kind", k)].prior(kind_components, source=f"{source} (kind {k}: {int((kinds == k).sum())} events)"),
                                 float(radius), G) for k in kind_names if ("kind", k) in acc}
    mixtures = {}
    for (tag, k), (centroids, scale) in clusters.items():
        kept = [j for j in range(kind_mixtures) if (tag, k, j) in acc]
        if tag == "mix" and kept:
            comps = [ChartPrior(acc[("mix", k, j)].prior(kind_components, source=f"{source} (kind {k}, cluster {j}: "
                                                          f"{int((labels[('mix', k)] == j).sum())} events)"), float(radius), G) for j in kept]
            mixtures[k] = ChartMixture(comps, centroids[kept], scale, k)
    if not test.any():
        return DatasetPriors(pca, chart, kind_charts, test, sites, [], [], [], None, mixtures, {})

    # pass 2: the held-out events against the training priors
    kk = lambda prior: [min(k, prior.n_components) for k in ks]  # noqa: E731
    train_pca = acc["train_pca"].prior(max(ks))
    train_chart = ChartPrior(acc["train_chart"].prior(max(ks)), float(radius), G)
    site_priors = {key[1]: acc[key].prior(min(max(ks), int((train & (sites == key[1])).sum()) - 1)) for key in acc if key[0:1] == ("site",)}
    kind_priors = {key[1]: ChartPrior(acc[key].prior(max(ks)), float(radius), G) for key in acc if key[0:1] == ("train_kind",)}
    flat, per_site, charted = _Errors(ks), _Errors(ks), _Errors(ks)
    flat.used[:] = kk(train_pca)
    charted.used[:] = kk(train_chart)
    per_kind = {k: _Errors(ks) for k in kind_priors}
    for k, e in per_kind.items():
        e.used[:] = kk(kind_priors[k].pca)
    train_mixtures = {}  # kind: (ChartMixture of the training share, its _Errors)
    for (tag, k), (centroids, scale) in clusters.items():
        kept = [j for j in range(kind_mixtures) if (tag, k, j) in acc]
        if tag == "train_mix" and kept:
            comps = [ChartPrior(acc[("train_mix", k, j)].prior(max(ks)), float(radius), G) for j in kept]
            errors = _Errors(ks)
            errors.used[:] = np.min([kk(c.pca) for c in comps], axis=0)
            train_mixtures[k] = (ChartMixture(comps, centroids[kept], scale, k), errors)
    test_order = order[test[order]]
    done = 0
    for idx, d in ds.chunks(test_order, size=chunk):
        dd = d.astype(np.float64)
        flat.err2 += project_errors(train_pca, dd, flat.used)
        sq = float((dd**2).sum())
        flat.ref2 += sq
        flat.vectors += dd.shape[0] * V
        for s in np.unique(sites[idx]):
            sel = sites[idx] == s
            prior = site_priors.get(s)
            per_site.ref2 += float((dd[sel] ** 2).sum())
            per_site.vectors += int(sel.sum()) * V
            if prior is None:
                per_site.err2 += float((dd[sel] ** 2).sum())
            else:
                used = kk(prior)
                per_site.used = np.maximum(per_site.used, used)
                per_site.err2 += project_errors(prior, dd[sel], used)
        for i, c, e in zip(idx, centres[idx], dd):
            ch = surface.chart(int(c), radius, G)
            err2, trip2 = chart_errors(train_chart, ch, e, charted.used)
            charted.err2 += err2
            charted.trip2 += trip2
            charted.ref2 += float((e**2).sum())
            charted.vectors += V
            k = kinds[i]
            targets = []
            if k in per_kind:
                targets.append((kind_priors[k], per_kind[k]))
            if k in train_mixtures:
                mixture, errors = train_mixtures[k]
                targets.append((mixture.components[mixture.choose(cond[i])[0]], errors))
            for prior, errors in targets:
                err2, trip2 = chart_errors(prior, ch, e, errors.used)
                errors.err2 += err2
                errors.trip2 += trip2
                errors.ref2 += float((e**2).sum())
                errors.vectors += V
        done += len(idx)
        progress("held-out", done, len(test_order))
    by_kind = None
    if multi_kind:
        rows = {k: per_kind[k].rows(ks, chart=True) for k in sorted(per_kind)}
        pooled = []
        for i, k in enumerate(ks):
            err = sum(e.err2[i] for e in per_kind.values())
            ref = sum(e.ref2 for e in per_kind.values())
            n = sum(e.vectors for e in per_kind.values()) // V
            pooled.append({"components": int(k), "relative": float(np.sqrt(err / ref)) if ref > 0 else 0.0,
                           "rms_mm": 1000.0 * float(np.sqrt(err / (n * V))) if n else 0.0})
        by_kind = {"kinds": rows, "pooled": pooled if rows else [], "skipped": [k for k in kind_names if k not in per_kind]}
    by_kind_mixture = {k: errors.rows(ks, chart=True) for k, (_, errors) in sorted(train_mixtures.items())}
    return DatasetPriors(pca, chart, kind_charts, test, sites, flat.rows(ks), per_site.rows(ks), charted.rows(ks, chart=True), by_kind,
                         mixtures, by_kind_mixture)


def _routes(acc, idx, kinds, sites, train, labels):
    """(accumulator key, bool [B] of the chunk's events it takes) for every accumulator but the
    pooled two; ``labels`` the mixtures' cluster labels (see build_dataset_priors)."""
    k, s, t = kinds[idx], sites[idx], train[idx]
    for key in acc:
        if key in ("pca", "chart"):
            continue
        if key in ("train_pca", "train_chart"):
            sel = t
        elif key[0] == "kind":
            sel = k == key[1]
        elif key[0] == "train_kind":
            sel = t & (k == key[1])
        elif key[0] in ("mix", "train_mix"):
            sel = labels[key[:2]][idx] == key[2]
        else:  # ("site", s)
            sel = t & (s == key[1])
        if sel.any():
            yield key, sel


def _stderr_progress(stage, done, total):
    print(f"\rprior-build: {stage} {done}/{total} events", end="\n" if done == total else "", file=sys.stderr, flush=True)
