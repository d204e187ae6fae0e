"""Which contact prior supervises the contact blend shapes of a fit, and where it is placed:
the chart prior of the contact kind recognised from the tracked hand (or a named kind), the
localized or the global PCA prior (:func:`fit_prior`)."""

from __future__ import annotations

import pathlib

from ..errors import UserError
from .fit_config import CONTACT_GAP, PRIOR_KINDS, FitConfig
from .frames import FrameData, build_models, contact_centre, contact_site_mask, hand_in_head_frame

__all__ = ["fit_prior"]


def _prior_file(kind: str, path) -> pathlib.Path:
    """The prior file of a fit: ``path``, or the shipped asset of ``kind``; one-line UserError
    when it is missing."""
    from ..prior import chart, pca

    if path is not None:
        f = pathlib.Path(path)
        if not f.exists():
            raise UserError(f"--prior-path: {f} does not exist")
        return f
    f = pathlib.Path(chart.DEFAULT_CHART_PRIOR_PATH if kind == "chart" else pca.DEFAULT_PRIOR_PATH)
    if not f.exists():
        raise UserError(f"prior: the shipped {kind} prior {f} is missing (pass --prior-path FILE, or --prior-kind localized/global)")
    return f


def _load_pca_prior(path):
    from ..prior.pca import PcaPrior

    try:
        return PcaPrior.load(path)
    except (ValueError, KeyError) as exc:
        raise UserError(f"{path}: not a per-vertex PCA prior ({exc})") from None


def _chart_prior_of_kind(path: pathlib.Path, choice: str, head, data: "FrameData | None") -> tuple[pathlib.Path, dict]:
    """The chart prior file for ``choice`` (FitConfig.prior_contact_kind) beside the pooled chart
    file ``path``: its companion ``<stem>_<kind>.npz``, or ``path`` itself ("pooled", no contact,
    or, with "auto", no companion of that kind). Returns (file, info: contact_kind asked / found,
    contact_kind_used, and the classifier's evidence)."""
    from ..prior.scenarios import SCENARIO_KINDS, classify_contact

    if choice not in ("auto", "pooled", *SCENARIO_KINDS):
        raise UserError(f"--prior-contact-kind: expected auto, pooled or one of {', '.join(SCENARIO_KINDS)}, got {choice!r}")
    info = {"contact_kind": choice, "contact_kind_used": "pooled", "contact_kind_evidence": None}
    if choice == "pooled" or data is None:
        return path, info
    kind = choice
    if choice == "auto":
        found = classify_contact(head, build_models(data.hand_side, data.models)[1], hand_in_head_frame(head, data), max_gap=CONTACT_GAP)
        if found is None:
            return path, info
        kind = found["kind"]
        info["contact_kind_evidence"] = {"kind": kind, "shares": found["shares"], "extended": found["extended"],
                                         "normal_y": found["normal_y"], "slide_m": found["slide_m"]}
    companion = path.with_name(f"{path.stem}_{kind}.npz")
    if not companion.exists():
        if choice != "auto":
            raise UserError(f"--prior-contact-kind {kind}: no chart prior of that kind beside {path} (expected {companion.name})")
        return path, info
    info["contact_kind_used"] = kind
    return companion, info


def _mixture_component(chart, path: pathlib.Path, kind_info: dict, head, centre, enabled: bool):
    """(chart prior, info) of a fit: the component of the kind's mixture (``<path stem>_mixture.npz``
    beside the kind's chart prior ``path``) nearest the tracked contact's condition (its vertex's
    rest position on the template, its depth), or ``chart`` itself (info None) without a kind,
    a contact or a mixture, or when ``enabled`` is False."""
    from ..prior.mixture import ChartMixture, contact_conditions

    kind = kind_info.get("contact_kind_used")
    if not enabled or centre is None or kind in (None, "pooled"):
        return chart, None
    mixture_path = path.with_name(f"{path.stem}_mixture.npz")
    if not mixture_path.exists():
        return chart, None
    try:
        mixture = ChartMixture.load(mixture_path)
    except (ValueError, KeyError) as exc:
        raise UserError(f"{mixture_path}: not a chart-prior mixture ({exc})") from None
    condition = contact_conditions(head.v_template.detach().cpu().numpy(), [centre["vertex"]], [centre["depth_m"]])[0]
    j, distance = mixture.choose(condition)
    return mixture.components[j], {"source": str(mixture_path), "component": j, "components": len(mixture.components),
                                   "distance": distance, "condition": [float(x) for x in condition]}


def fit_prior(config: FitConfig, head, data: "FrameData | None"):
    """(prior or None, info dict) of a fit, per ``config.prior_kind`` (docs/fit_prior.md):

    * "global": the per-vertex PCA prior (``config.prior_path`` or the shipped asset);
    * "localized": that prior cut to the contact site (:func:`contact_site_mask`,
      ``config.prior_radius``); no site vertex, no frames, or radius None: the global prior;
    * "chart": the chart prior (``config.prior_path`` or the shipped chart asset, or its
      companion of the contact's kind, ``config.prior_contact_kind``) placed at the contact
      vertex of :func:`contact_centre` on the head model's template
      (:meth:`~warpavatar.prior.chart.ChartPrior.at_vertex`); no contact (hand > 1 cm off the
      head in every frame) or no frames: the shipped global per-vertex prior (``fallback``).

    info (fit_config.json "prior"): kind (asked), used ("chart" / "localized" / "global": what
    supervises N), source (file), components, and per kind: localized, radius_m, vertex_count
    (localised); centre_vertex, centre_frame, depth_mm, chart_vertex_count, contact_kind (asked),
    contact_kind_used (the companion's kind, or "pooled"), contact_kind_evidence, mixture (None, or
    the component chosen of the kind's mixture: source, component, components, distance in the
    mixture's scaled condition space, condition: contact position m and depth m) (chart); fallback
    (a reason, or None)."""
    if not config.use_prior:
        return None, {"kind": None, "used": None, "localized": False, "radius_m": None, "vertex_count": None, "components": None}
    kind = config.prior_kind
    if kind not in PRIOR_KINDS:
        raise UserError(f"--prior-kind: expected one of {', '.join(PRIOR_KINDS)}, got {kind!r}")
    if kind == "chart":
        from ..prior.chart import ChartPrior, ChartSurface

        path = _prior_file("chart", config.prior_path)
        centre = None if data is None else contact_centre(head, data)
        path, kind_info = _chart_prior_of_kind(path, config.prior_contact_kind, head, data if centre is not None else None)
        try:
            chart = ChartPrior.load(path)
        except (ValueError, KeyError) as exc:
            raise UserError(f"{path}: not a chart prior ({exc})") from None
        chart, mixture_info = _mixture_component(chart, path, kind_info, head, centre, config.prior_mixture)
        info = {"kind": "chart", "used": "chart", "source": str(path), "components": None, "centre_vertex": None,
                "centre_frame": None, "depth_mm": None, "chart_vertex_count": None, "chart_radius_m": chart.radius,
                "fallback": None, **kind_info, "mixture": mixture_info}
        if centre is None:
            shipped = _prior_file("global", None)
            prior = _load_pca_prior(shipped)
            reason = "no fit frames" if data is None else f"no frame has the hand within {CONTACT_GAP * 100:.0f} cm of the head"
            info.update(used="global", source=str(shipped), components=prior.n_components, fallback=reason)
            return prior, info
        surface = ChartSurface(head.v_template.detach().cpu().numpy(), head.faces.cpu().numpy())
        prior = chart.at_vertex(surface, centre["vertex"], config.prior_components)
        info.update(components=prior.n_components, centre_vertex=centre["vertex"], centre_frame=centre["frame"],
                    depth_mm=1000.0 * centre["depth_m"],
                    chart_vertex_count=int(len(surface.chart(centre["vertex"], chart.radius, chart.resolution).vertex_ids)))
        return prior, info
    path = _prior_file("global", config.prior_path)
    prior = _load_pca_prior(path)
    info = {"kind": kind, "used": "global", "source": str(path), "localized": False, "radius_m": None, "vertex_count": None,
            "components": prior.n_components}
    if kind == "localized":
        info["radius_m"] = config.prior_radius
        if config.prior_radius is not None and data is not None:
            mask = contact_site_mask(head, data, config.prior_radius)
            info["vertex_count"] = int(mask.sum())
            if int(mask.sum()) > 0:
                prior = prior.localized(mask.numpy())
                info.update(localized=True, used="localized", components=prior.n_components)
    return prior, info
